"""Cases a fresh-eyes review found by using the library as a user would; each a regression."""

from __future__ import annotations

import time
import warnings

import control
import numpy as np
import pytest
from filterpy.common import Q_discrete_white_noise, Saver
from filterpy.kalman import KalmanFilter

from filterpy_noisecov import (
    CovarianceStructure,
    DimensionError,
    LinearModel,
    ModelError,
    NoiseStructure,
    estimate,
    estimate_statespace,
    simulate,
    tune,
)
from filterpy_noisecov.cli import main
from filterpy_noisecov.testing.internals import inverse_and_logdet


def test_r_floor_is_relative_to_each_channel_not_to_the_loudest():
    """A loud sensor (1e6) next to a quiet one (1e-4): the quiet one keeps its own R (the
    floor used to be 1e-6 of the largest eigenvalue of S, 25 000 times the quiet R)."""
    model = LinearModel(np.diag([0.9, 0.8]), np.eye(2))
    T = np.diag([1e6, 1e-4])
    z = simulate(model, T, T, 20000, rng=0)
    kf = KalmanFilter(dim_x=2, dim_z=2)
    kf.F, kf.H, kf.Q, kf.R = np.diag([0.9, 0.8]), np.eye(2), 2 * T, 2 * T
    tuned, report = tune(kf, z, q_structure="diagonal", r_structure="diagonal")
    se = report.estimate.standard_errors
    assert abs(tuned.R[1, 1] - 1e-4) < 4 * se[-1]  # within 4 SE of the truth
    assert not report.adjustments


def test_statespace_takes_a_siso_log_as_a_vector_and_refuses_a_batch():
    sys = control.ss([[0.9]], [[1.0]], [[1.0]], 0, dt=1)
    y = simulate(LinearModel([[0.9]], [[1.0]]), 0.5, 1.0, 4000, rng=0)
    as_column = estimate_statespace(sys, y)
    assert np.allclose(estimate_statespace(sys, y[:, 0]).Q, as_column.Q)
    assert np.allclose(estimate_statespace(sys, y[:, 0].tolist()).Q, as_column.Q)
    with pytest.raises(DimensionError, match=r"outputs has shape \(4, 1000, 1\).*one log"):
        estimate_statespace(sys, y.reshape(4, 1000, 1), refine=False)


def test_tune_accepts_a_saver_after_to_array_and_names_a_batch_as_given():
    kf = KalmanFilter(dim_x=2, dim_z=1)
    kf.F, kf.H = np.array([[1.0, 1.0], [0.0, 1.0]]), np.array([[1.0, 0.0]])
    kf.Q, kf.R = Q_discrete_white_noise(2, 1.0, 0.3), np.eye(1)
    truth = LinearModel(kf.F, kf.H, G=[[0.5], [1.0]])
    z = simulate(truth, [[0.1]], [[1.0]], 3000, rng=1)
    saver = Saver(kf)
    for zk in z:
        kf.predict()
        kf.update(zk)
        saver.save()
    saver.to_array()  # filterpy's usual next step: x_prior becomes an ndarray
    tuned, report = tune(kf, saver, q_structure="scale")
    scale, se = report.estimate.entries[0], report.estimate.standard_errors[0]
    assert np.allclose(tuned.Q, scale * kf.Q)  # Q = c kf.Q, the "scale" structure
    assert abs(scale - 0.1 / 0.3) < 4 * se  # the truth is 0.1 G G^T = kf.Q / 3
    with pytest.raises(DimensionError, match=r"zs has shape \(3, 1000, 1\).*one log"):
        tune(kf, z.reshape(3, 1000, 1))


def test_an_interior_is_found_when_fixed_entries_need_a_large_free_diagonal():
    """Q = [[0.01, 0.5], [0.5, free]] is PSD only for Q11 >= 25: the barrier method must
    start (it used to fall back to 50 000 unconverged ADMM iterations and return an
    indefinite Q)."""
    model = LinearModel(np.diag([0.9, 0.5]), np.eye(2))
    z = simulate(model, [[1.0, 0.3], [0.3, 0.5]], np.diag([0.2, 0.1]), 20000, rng=0)
    structure = NoiseStructure(Q=[[0.01, 0.5], [0.5, np.nan]], R="diagonal")
    start = time.perf_counter()
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no ConvergenceWarning, no IndefiniteEstimateWarning
        warnings.filterwarnings("ignore", message="the PSD-constrained estimate lies on")
        result = estimate(model, z, Q0=np.eye(2), R0=np.eye(2), structure=structure)
    assert time.perf_counter() - start < 30  # a hang guard, not a benchmark
    assert np.linalg.eigvalsh(result.Q)[0] >= -1e-12 * result.Q[1, 1]
    assert result.Q[1, 1] == pytest.approx(25.0, rel=1e-6) and result.on_boundary


def test_nearly_symmetric_known_entries_give_an_exactly_symmetric_matrix():
    structure = CovarianceStructure.known_entries([[np.nan, 0.3], [0.300001, np.nan]], "Q")
    assert np.array_equal(structure.offset, structure.offset.T)


@pytest.mark.parametrize(
    "matrix",
    [[[0.0]], [[1.0, 1.0], [1.0, 1.0]], [[np.nan, 0.0], [0.0, 1.0]], np.zeros((3, 3))],
)
def test_a_singular_matrix_has_a_nan_inverse_and_sign_zero_in_every_branch(matrix):
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        inv, _, sign = inverse_and_logdet(np.asarray(matrix, dtype=float)[None])
    assert np.all(np.isnan(inv)) and sign[0] == 0.0


def test_a_2x2_with_huge_entries_does_not_overflow():
    M = np.array([[[1e200, 0.0], [0.0, 2e200]]])
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        inv, logdet, sign = inverse_and_logdet(M)
    assert np.allclose(inv[0], np.diag([1e-200, 5e-201]), rtol=1e-12, atol=0)
    assert logdet[0] == pytest.approx(np.log(2.0) + 400 * np.log(10.0)) and sign[0] == 1.0


def test_options_the_adapter_sets_are_refused_with_the_adapter_spelling():
    kf = KalmanFilter(dim_x=1, dim_z=1)
    z = np.random.default_rng(0).standard_normal((100, 1))
    with pytest.raises(ModelError, match=r"structure: set q_structure=\.\.\. and r_structure"):
        tune(kf, z, structure=NoiseStructure(Q="diagonal"))


def test_a_1d_h_gets_reshape_advice_not_a_scalar_one():
    kf = KalmanFilter(dim_x=2, dim_z=1)
    kf.H = np.array([1.0, 0.0])
    z = np.random.default_rng(0).standard_normal((100, 1))
    with pytest.raises(DimensionError, match=r"reshape it: kf\.H = np\.reshape\(kf\.H, \(1, 2\)\)"):
        tune(kf, z)


def test_refinement_options_without_refinement_are_refused(tmp_path, capsys):
    model = LinearModel([[0.9]], [[1.0]])
    z = simulate(model, 0.5, 1.0, 2000, rng=0)
    with pytest.raises(ModelError, match=r"max_iterations=3 steer.*refine=True"):
        estimate(model, z, filter_gain=[[0.3]], max_iterations=3)
    assert estimate(model, z, filter_gain=[[0.3]], max_iterations=3, refine=True).passes >= 1
    model_file = tmp_path / "m.json"
    model_file.write_text('{"F": [[0.9]], "H": [[1.0]], "filter_gain": [[0.3]]}')
    np.save(tmp_path / "z.npy", z)
    assert (
        main(["estimate", str(model_file), str(tmp_path / "z.npy"), "--max-iterations", "3"]) == 2
    )
    assert "--max-iterations steer(s) the refinement" in capsys.readouterr().err
