"""The two realisations of the innovation filter agree, and the fast paths change no result."""

from __future__ import annotations

import numpy as np
import pytest
import threadpoolctl

from filterpy_noisecov import (
    LinearModel,
    NoiseStructure,
    estimate_cm,
    innovations,
    simulate,
    steady_state_gain,
)
from filterpy_noisecov.testing.internals import (
    SchurFilter,
    TransferFilter,
    as_time_series,
    autocovariance_module,
    innovation_filter,
    innovations_module,
)
from filterpy_noisecov.testing.strategies import build_stable_matrix

#: (n, p, m): scalar, with inputs, the long-log benchmark's size, complex pairs, wider.
SIZES = [(1, 1, 0), (2, 1, 1), (4, 2, 0), (3, 2, 1), (6, 3, 0), (8, 2, 0)]


def _model(seed: int, n: int, p: int, m: int, radius: float = 0.95) -> LinearModel:
    rng = np.random.default_rng(seed)
    F = build_stable_matrix(rng, n, radius)
    H = rng.standard_normal((p, n))
    if not m:
        return LinearModel(F, H)
    return LinearModel(F, H, B=rng.standard_normal((n, m)), D=rng.standard_normal((p, m)))


def _gain(model: LinearModel) -> np.ndarray:
    return steady_state_gain(model, np.eye(model.n_states), np.eye(model.n_outputs)).filter_gain


@pytest.mark.parametrize(("seed", "size"), list(enumerate(SIZES)))
def test_transfer_functions_equal_the_schur_recursion(seed, size):
    """Same innovations (batched, with inputs and a prior state) to round-off, in one piece
    and in chunks with the state carried across."""
    n, p, m = size
    model = _model(seed, n, p, m)
    L = _gain(model)
    rng = np.random.default_rng(100 + seed)
    z, u = rng.standard_normal((3, 3000, p)), rng.standard_normal((3, 3000, m))
    x0 = 10.0 * rng.standard_normal((3, n))
    schur, transfer = SchurFilter(model, L), TransferFilter(model, L)
    reference = schur.run(z, u, schur.start(x0))[0]
    state, pieces = transfer.start(x0), []
    for begin in range(0, 3000, 701):
        e, state = transfer.run(z[:, begin : begin + 701], u[:, begin : begin + 701], state)
        pieces.append(e)
    scale = np.abs(reference).max()
    assert np.abs(np.concatenate(pieces, axis=1) - reference).max() <= 1e-12 * scale


def test_the_chosen_filter_is_accurate_even_when_the_polynomial_form_is_not():
    """Ten repeated poles at 0.97 make the characteristic polynomial's coefficients
    ill-conditioned: whichever realisation is picked must match the Schur recursion."""
    n = 10
    F = 0.97 * np.eye(n) + np.diag(np.full(n - 1, 0.5), 1)
    H = np.zeros((1, n))
    H[0, -1] = 1.0
    model = LinearModel(F, H)
    L = np.zeros((n, 1))  # K = 0: Fbar = F
    z = np.random.default_rng(0).standard_normal((5000, 1))
    schur = SchurFilter(model, L)
    reference = schur.run(z, np.zeros((5000, 0)), np.zeros(n))[0]
    chosen = innovation_filter(model, L)
    got = chosen.run(z, np.zeros((5000, 0)), chosen.start(np.zeros(n)))[0]
    assert np.abs(got - reference).max() <= 1e-10 * np.abs(reference).max()


def test_larger_models_use_the_schur_recursion():
    model = _model(3, 16, 2, 0)
    assert isinstance(innovation_filter(model, _gain(model)), SchurFilter)


@pytest.mark.parametrize(("seed", "size"), list(enumerate(SIZES[:5])))
def test_cm_estimates_do_not_depend_on_the_filter_realisation(monkeypatch, seed, size):
    """Every estimate and standard error equal to the Schur path's within 1e-10 relative."""
    n, p, m = size
    model = _model(seed, n, p, m, radius=0.9)
    L = _gain(model)
    rng = np.random.default_rng(seed)
    u = rng.standard_normal((20_000, m)) if m else None
    z = simulate(model, np.eye(n), 0.5 * np.eye(p), 20_000, inputs=u, rng=seed)
    structure = NoiseStructure(Q="diagonal", R="diagonal")

    def run() -> object:
        return estimate_cm(
            model, z, inputs=u, filter_gain=L, structure=structure, constraint="none"
        )

    fast = run()
    monkeypatch.setattr(autocovariance_module, "innovation_filter", SchurFilter)
    slow = run()
    for a, b in ((fast.theta, slow.theta), (fast.standard_errors, slow.standard_errors)):
        assert np.allclose(a, b, rtol=1e-10, atol=0)


def test_public_innovations_are_chunked_and_equal_one_pass(monkeypatch):
    model = _model(2, 4, 2, 0)
    L = _gain(model)
    z = np.random.default_rng(1).standard_normal((2, 4000, 2))
    whole = innovations(model, z, filter_gain=L, x0=np.ones(4))
    monkeypatch.setattr(innovations_module, "CHUNK_ELEMENTS", 600)  # 256-sample chunks
    chunked = innovations(model, z, filter_gain=L, x0=np.ones(4))
    assert np.array_equal(whole.shape, chunked.shape)
    assert np.abs(chunked - whole).max() <= 1e-12 * np.abs(whole).max()


def _blas_threads() -> list[int]:
    return [
        lib["num_threads"] for lib in threadpoolctl.threadpool_info() if lib["user_api"] == "blas"
    ]


def test_estimation_runs_on_one_blas_thread_and_restores_the_setting(monkeypatch):
    """The data passes see one BLAS thread; the caller's setting is back afterwards."""
    seen = []
    real = autocovariance_module.lagged_sums

    def spy(*args, **kwargs):
        seen.append(_blas_threads())
        return real(*args, **kwargs)

    monkeypatch.setattr(autocovariance_module, "lagged_sums", spy)
    model = _model(0, 1, 1, 0)
    z = simulate(model, np.eye(1), np.eye(1), 20_000, rng=0)
    with threadpoolctl.threadpool_limits(2, user_api="blas"):
        before = _blas_threads()
        estimate_cm(model, z, filter_gain=_gain(model))
        after = _blas_threads()
    assert seen and all(threads == [1] * len(threads) for threads in seen)
    assert after == before


def test_a_float64_log_is_read_in_place_and_never_written():
    """No copy of a usable log, and the caller's array stays writeable and unchanged."""
    model = _model(1, 1, 1, 1)
    u = np.random.default_rng(0).standard_normal((20_000, 1))
    z = simulate(model, np.eye(1), np.eye(1), 20_000, inputs=u, rng=1)
    z_before, u_before = z.copy(), u.copy()
    estimate_cm(model, z, inputs=u, filter_gain=_gain(model))
    assert z.flags.writeable and u.flags.writeable
    assert np.array_equal(z, z_before) and np.array_equal(u, u_before)
    view = as_time_series(z, "measurements", 1, channel_name="n_outputs")
    assert np.shares_memory(view, z) and not view.flags.writeable


def test_standard_errors_of_a_large_batch_equal_those_of_each_run_alone():
    """Many runs take Bartlett's formula through its bilinear form (one evaluation per pair
    of basis matrices); each run alone evaluates it at its own autocovariances."""
    model = LinearModel([[0.8, 0.3], [-0.2, 0.6]], [[1.0, 0.0], [0.5, 1.0]])
    z = simulate(model, 0.3 * np.eye(2), 0.5 * np.eye(2), 2000, n_runs=60, rng=2)
    L = steady_state_gain(model, np.eye(2), np.eye(2)).filter_gain
    batch = estimate_cm(model, z, filter_gain=L, constraint="none")
    for run in (0, 17, 59):
        alone = estimate_cm(model, z[run], filter_gain=L, constraint="none")
        assert np.allclose(batch.theta[run], alone.theta, rtol=1e-12, atol=0)
        assert np.allclose(
            batch.parameter_covariance[run], alone.parameter_covariance, rtol=1e-10, atol=0
        )


def test_a_zero_prior_state_starts_the_transfer_filters_at_rest():
    """x0 = 0 (the default) skips the free-response products: the same shape and zeros as
    the general formula gives, for one log and for a batch."""
    model = _model(1, 3, 2, 1)
    transfer = TransferFilter(model, _gain(model))
    for lead in ((), (4,)):
        zero = transfer.start(np.zeros((*lead, 3)))
        general = transfer.start(np.full((*lead, 3), 1e-300))
        assert zero.shape == general.shape
        assert not zero.any()
