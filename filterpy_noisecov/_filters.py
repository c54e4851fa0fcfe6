"""Fixed-gain innovation filters: the linear map ``(z, u) -> e`` run over whole logs.

The filter ``x[k+1|k] = Fbar x[k|k-1] + K_p z[k] + (B - K_p D) u[k]``,
``e[k] = z[k] - H x[k|k-1] - D u[k]`` has two realisations here, equal up to
round-off:

* :class:`TransferFilter`: each output of ``e`` as a sum of rational transfer
  functions of the measurements and inputs with the common denominator
  ``det(I - Fbar q^-1)``, one ``scipy.signal.lfilter`` call per (output, channel)
  pair on real data. No BLAS, no ``(N, n)`` state series: the floor for small ``n``.
* :class:`SchurFilter`: the state recursion on the Schur form of ``Fbar``
  (:meth:`~filterpy_noisecov._linalg.SchurForm.recursion`); backward stable for
  any ``n``, and the fallback when the polynomial form would lose accuracy.

:func:`innovation_filter` picks one. Both carry a state across chunks of a log,
so a long log streams through in pieces with results equal to one pass.
"""

from __future__ import annotations

from typing import Protocol

import numpy as np
import scipy.signal

from ._arguments import closed_loop_matrix
from ._linalg import FloatArray, SchurForm, power_stack, right_multiply, spectral_radius
from ._model import LinearModel

__all__ = [
    "InnovationFilter",
    "SchurFilter",
    "TransferFilter",
    "innovation_filter",
]

#: Largest state dimension run as transfer functions (polynomial coefficients of higher
#: orders lose accuracy; the Schur recursion is used beyond).
MAX_TRANSFER_ORDER = 10
#: The transfer functions are used only if their impulse responses match the state-space
#: ones to this fraction of the response's l1 norm.
TRANSFER_RTOL = 1e-12


class InnovationFilter(Protocol):
    """What the data passes need from an innovation filter."""

    #: Temporaries per sample and run, in float64 units (sizes the chunks of a pass).
    width: int

    def start(self, x0: FloatArray) -> FloatArray:
        """The filter's carried state for the prior state estimate ``x0`` (``(..., n)``)."""

    def run(self, z: FloatArray, u: FloatArray, state: FloatArray) -> tuple[FloatArray, FloatArray]:
        """Innovations of one stretch ``(..., N, p)`` and the state to continue from."""


class SchurFilter:
    """The innovation recursion on the Schur form of ``Fbar`` (state: the prior estimate)."""

    def __init__(self, model: LinearModel, filter_gain: FloatArray) -> None:
        self.model = model
        self.predictor_gain = model.F @ filter_gain
        self.closed_loop = closed_loop_matrix(model, filter_gain)
        self.schur = SchurForm(self.closed_loop)
        self.width = 4 * max(model.n_states, model.n_outputs)  # complex states, drive, output

    def start(self, x0: FloatArray) -> FloatArray:
        return x0

    def run(self, z: FloatArray, u: FloatArray, state: FloatArray) -> tuple[FloatArray, FloatArray]:
        model, Kp = self.model, self.predictor_gain
        drive = right_multiply(z, Kp.T)
        if model.n_inputs:
            drive = drive + right_multiply(u, (model.B - Kp @ model.D).T)
        x_prior = self.schur.recursion(drive, state)
        e = z - right_multiply(x_prior, model.H.T)
        if model.n_inputs:
            e = e - right_multiply(u, model.D.T)
        x_next = x_prior[..., -1, :] @ self.closed_loop.T + drive[..., -1, :]
        return np.asarray(e), np.asarray(x_next)


class TransferFilter:
    """The innovations as transfer functions ``e_i = sum_j b_ij(q^-1) / a(q^-1) w_j``.

    ``w`` stacks the measurements and the inputs; ``a`` is the characteristic
    polynomial of ``Fbar`` and the numerators follow from the Markov parameters
    ``H Fbar^(k-1) [K_p, B - K_p D]`` (exact for ``k <= n`` by Cayley-Hamilton).
    The carried state is, per output, the sum of the direct-form-II-transposed
    states of its filters (they share ``a``, so the sum is what the output sees).
    """

    def __init__(self, model: LinearModel, filter_gain: FloatArray) -> None:
        n, p = model.n_states, model.n_outputs
        Kp = model.F @ filter_gain
        Fbar = closed_loop_matrix(model, filter_gain)
        self.n_outputs = p
        self.width = p  # the innovations; each lfilter result is one output's worth
        self.closed_loop = Fbar
        self.denominator = np.real(np.poly(Fbar)) if n else np.ones(1)
        #: x[k+1] = Fbar x[k] + gains w[k] and e[k] = direct w[k] - H x[k], w = (z, u).
        self.gains = gains = np.concatenate([Kp, model.B - Kp @ model.D], axis=1)
        self.direct = direct = np.concatenate([np.eye(p), -model.D], axis=1)
        powers = power_stack(model.H, Fbar, n)  # H Fbar^k, k = 0 .. n-1
        markov = powers @ gains  # (n, p, p + m): H Fbar^(k-1) [K_p, B - K_p D], k = 1 .. n
        a = self.denominator
        numerators = np.empty((p, p + model.n_inputs, n + 1))
        for m in range(n + 1):  # coefficient of q^-m: a_m direct - sum_k a_(m-k) H Fbar^(k-1) g
            numerators[:, :, m] = a[m] * direct - np.einsum("k,kij->ij", a[:m][::-1], markov[:m])
        self.numerators = numerators
        self.free_response = -powers  # e[k] = -H Fbar^k x0 from the prior alone, k < n
        # zi[m] = sum_{l <= m} a[l] y[m - l] turns a zero-input response y into lfilter's state.
        self.toeplitz = np.array(
            [[a[r - c] if c <= r else 0.0 for c in range(n)] for r in range(n)]
        )

    def start(self, x0: FloatArray) -> FloatArray:
        if not x0.any():  # the default x0 = 0 starts every filter at rest
            return np.zeros((*x0.shape[:-1], self.n_outputs, len(self.toeplitz)))
        free = np.einsum("kin,...n->...ik", self.free_response, x0)  # (..., p, n)
        return np.asarray(free @ self.toeplitz.T)

    def run(self, z: FloatArray, u: FloatArray, state: FloatArray) -> tuple[FloatArray, FloatArray]:
        p = self.n_outputs
        lead = z.shape[:-2]
        if state.shape[:-2] != lead:
            state = np.broadcast_to(state, (*lead, *state.shape[-2:]))
        carried = np.zeros(state.shape)
        zero = np.zeros((*lead, state.shape[-1]))
        outputs: list[FloatArray] = []
        for i in range(p):
            total: FloatArray | None = None
            for j in range(self.numerators.shape[1]):
                signal = z[..., j] if j < p else u[..., j - p]
                zi = state[..., i, :] if j == 0 else zero
                out, zf = scipy.signal.lfilter(
                    self.numerators[i, j], self.denominator, signal, axis=-1, zi=zi
                )
                carried[..., i, :] += zf
                total = out if total is None else np.add(total, out, out=total)
            outputs.append(np.asarray(total))
        e = outputs[0][..., None] if p == 1 else np.stack(outputs, axis=-1)  # (..., N, p)
        return np.asarray(e), carried


def _transfer_matches(transfer: TransferFilter, H: FloatArray) -> bool:
    """Whether the transfer functions reproduce the state-space impulse responses
    (until they decay below 1e-18, at most 4096 samples)."""
    Fbar = transfer.closed_loop
    rho = spectral_radius(Fbar)
    decay = np.log(1e-18) / np.log(rho) if 0.0 < rho < 1.0 else 0.0
    horizon = int(np.clip(np.ceil(decay), 4 * len(Fbar) + 4, 4096))
    markov = power_stack(H, Fbar, horizon) @ transfer.gains  # H Fbar^k [K_p, B - K_p D]
    impulse = np.zeros(horizon + 1)
    impulse[0] = 1.0
    expected = np.concatenate([transfer.direct[None], -markov], axis=0)  # (horizon + 1, p, p + m)
    size = 1.0 + float(np.abs(expected).sum(axis=0).max(initial=0.0))
    for (i, j), _ in np.ndenumerate(transfer.numerators[..., 0]):
        response = scipy.signal.lfilter(transfer.numerators[i, j], transfer.denominator, impulse)
        if np.abs(response - expected[:, i, j]).max() > TRANSFER_RTOL * size:
            return False
    return True


def innovation_filter(model: LinearModel, filter_gain: FloatArray) -> InnovationFilter:
    """The cheaper of the two realisations that is accurate for this model and gain.

    Transfer functions cost one ``lfilter`` per (output, channel) pair, the Schur
    recursion about two per state (complex ones cost three real ones): the
    transfer form is taken for small ``n`` when it has no more filters than
    ``2 n + 2`` and its impulse responses match the state-space ones.
    """
    n, p, m = model.n_states, model.n_outputs, model.n_inputs
    if 0 < n <= MAX_TRANSFER_ORDER and p * (p + m) <= 2 * n + 2:
        transfer = TransferFilter(model, filter_gain)
        if _transfer_matches(transfer, model.H):
            return transfer
    return SchurFilter(model, filter_gain)
