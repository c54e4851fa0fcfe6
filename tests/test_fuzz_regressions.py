"""Cases the fuzz survey (tests/test_fuzz.py, FUZZ_SURVEY=1) found, each kept as a regression.

Every one of them used to end in a numpy traceback, a RuntimeWarning or a covariance
that is not PSD; each must now give a valid answer or a documented error.
"""

from __future__ import annotations

import warnings

import numpy as np
import pytest
from filterpy.kalman import KalmanFilter
from scipy.signal import lfilter

from filterpy_noisecov import (
    CovarianceError,
    CovarianceStructure,
    DivergenceError,
    DivergenceWarning,
    IdentifiabilityError,
    IndefiniteEstimateWarning,
    LinearModel,
    ModelError,
    NoiseStructure,
    ShortLogWarning,
    estimate,
    tune,
)
from filterpy_noisecov.cli import main


def _assert_psd(M: np.ndarray, label: str) -> None:
    scale = float(np.abs(M).max())
    smallest = float(np.linalg.eigvalsh(M)[0])
    assert smallest >= -1e-12 * scale, f"{label}: smallest eigenvalue {smallest:.3g}, scale {scale}"


def _rotation_case(seed: int = 1267) -> tuple[LinearModel, np.ndarray]:
    F = np.array([[0.417, 0.681], [-0.681, 0.417]])
    H = np.array([[-0.21, -0.73]])
    rng = np.random.default_rng(seed)
    z = lfilter([1.0], [1.0, -0.99], rng.standard_normal((38, 1)), axis=0)
    return LinearModel(F, H), z + rng.standard_normal((1, 1))


def test_fixed_diagonal_with_fixed_r_leaves_no_r_parameter_for_admm():
    """Every R entry fixed: the PSD solver's R block has no parameter (was a reshape error)."""
    model, z = _rotation_case()
    structure = NoiseStructure(Q=np.array([[0.67, np.nan], [np.nan, 1.61]]), R=[[1.06]])
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # short log, boundary: expected and tested elsewhere
        result = estimate(model, z, Q0=np.eye(2), R0=np.eye(1), structure=structure)
    _assert_psd(result.Q, "Q")
    assert result.Q[0, 0] == 0.67 and result.Q[1, 1] == 1.61 and result.R[0, 0] == 1.06


def test_fixed_diagonal_estimate_is_psd_not_just_within_solver_tolerance():
    """Fixed diagonal, free off-diagonal at the boundary |Q10| = sqrt(Q00 Q11): the answer
    must be on the PSD side (was -1.2e-9 relative, ADMM's tolerance)."""
    model, z = _rotation_case()
    structure = NoiseStructure(Q=np.array([[0.67, np.nan], [np.nan, 1.61]]))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        result = estimate(model, z, Q0=np.eye(2), R0=np.eye(1), structure=structure)
    _assert_psd(result.Q, "Q")
    assert abs(result.Q[1, 0]) == pytest.approx(np.sqrt(0.67 * 1.61), rel=1e-6)  # on the boundary


def test_an_all_nan_pattern_is_the_full_structure():
    """An all-free NaN pattern is snapped onto the cone like "full" (R was -2.7e-10 < 0)."""
    assert CovarianceStructure.known_entries(np.full((2, 2), np.nan), "R").kind == "full"
    assert CovarianceStructure.known_entries([[np.nan, 0], [0, np.nan]], "R").kind == "diagonal"
    assert CovarianceStructure.known_entries([[np.nan, 1], [1, np.nan]], "R").kind != "diagonal"
    F = np.array([[0.645, -0.208, 0.227], [0.098, -0.11, 0.316], [-0.1, -0.122, 0.63]])
    H = np.eye(2, 3)
    z = np.random.default_rng(0).standard_normal((30, 2))
    L = np.array([[0.570777, 0.0321189], [0.0321189, 0.534818], [0.0782298, 0.131381]])
    q_known = np.array([[1.88, np.nan, np.nan], [np.nan, 1.65, 0.0], [np.nan, 0.0, np.nan]])
    structure = NoiseStructure(Q=q_known, R=np.full((2, 2), np.nan))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        result = estimate(LinearModel(F, H), z, filter_gain=L, structure=structure)
    _assert_psd(result.Q, "Q")
    _assert_psd(result.R, "R")


def test_barrier_method_stops_cleanly_when_newton_system_becomes_singular(tmp_path, capsys):
    """An unstable 4-state model, diagonal Q at zero in three directions (was LinAlgError)."""
    F = np.array(
        [
            [1.289, 0.238, 2.85, -2.211],
            [-0.554, -0.72, 2.803, -2.303],
            [-2.125, -1.534, -0.673, -1.917],
            [0.636, -0.946, 0.744, -0.049],
        ]
    )
    H = np.array([[-0.62, 0.5, 0.21, -0.27], [1.69, -2.07, -0.4, 0.7]])
    np.savez(tmp_path / "model.npz", F=F, H=H)
    rng = np.random.default_rng(65535)
    z = lfilter([1.0], [1.0, -0.99], rng.standard_normal((62, 2)), axis=0)
    np.savetxt(tmp_path / "data.csv", z + rng.standard_normal((1, 2)), delimiter=",")
    argv = ["estimate", str(tmp_path / "model.npz"), str(tmp_path / "data.csv")]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        assert main([*argv, "--q-structure", "diagonal", "--json", str(tmp_path / "o.json")]) == 0
    assert "ON THE BOUNDARY" in capsys.readouterr().out


def test_singular_innovation_covariance_in_threeom_is_a_divergence(tmp_path, capsys):
    """3-OM with three outputs and H = F: a singular S is a DivergenceError (was LinAlgError)."""
    F = np.array([[-1.08, 0.07, -0.42], [0.05, 1.17, 0.47], [-0.9, 0.46, 0.41]])
    kf = KalmanFilter(dim_x=3, dim_z=3)
    kf.F, kf.H, kf.B = F, F.copy(), F[:, :1].copy()
    rng = np.random.default_rng(14709)
    zs, us = rng.standard_normal((121, 3)), rng.standard_normal((121, 1))
    with pytest.raises(DivergenceError, match="diverged at sample"):
        tune(kf, zs, us=us, method="threeom")
    np.savez(tmp_path / "model.npz", F=[[1.5]], H=[[1.0], [0.0], [0.0]])
    rng = np.random.default_rng(358)
    z = lfilter([1.0], [1.0, -0.9], rng.standard_normal((156, 3)), axis=0)
    np.savetxt(tmp_path / "data.csv", z + rng.standard_normal((156, 3)), delimiter=",")
    argv = ["estimate", str(tmp_path / "model.npz"), str(tmp_path / "data.csv")]
    assert main([*argv, "--method", "threeom"]) == 2
    assert "diverged at sample" in capsys.readouterr().err


def test_a_diverged_threeom_run_raises_no_runtime_warning():
    """A measurement channel no state reaches (H row of zeros): NaN stays silent."""
    kf = KalmanFilter(dim_x=2, dim_z=3)
    kf.H = np.array([[1.0, 0.0], [0.0, 1.0], [0.0, 0.0]])
    rng = np.random.default_rng(0)
    zs = lfilter([1.0], [1.0, -0.9], rng.standard_normal((30, 3)), axis=0)
    zs = zs + rng.standard_normal((30, 3))
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)
        with pytest.raises(DivergenceError):
            tune(kf, zs, method="threeom")


def test_guesses_that_overflow_through_the_model_are_a_covariance_error():
    """Q0 = 1e300 seen through G = 1e8: a clear error, not an overflow warning."""
    H = [[1.15, 0.86, -0.09, 1.73], [-1.07, -1.87, -3.3, -1.83], [1.06, -0.96, 0.12, 1.01]]
    model = LinearModel(np.eye(4), H, G=np.array([[1e8], [0.0], [0.0], [0.0]]))
    z = np.random.default_rng(0).standard_normal((200, 3))
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)
        with pytest.raises(CovarianceError, match="overflows float64"):
            estimate(model, z, Q0=np.eye(1) * 1e300, R0=np.eye(3))


@pytest.mark.parametrize("method", ["cm", "threeom"])
def test_a_structure_with_nothing_free_is_refused_by_every_method(method):
    """Q fixed at zero and R fixed: nothing to estimate (3-OM used to fail in a reshape)."""
    F = np.array([[0.81, 1.2, -0.77], [1.66, -0.19, 0.38], [0.0, -0.05, -0.5]])
    model = LinearModel(F, [[0.0, 1.2, -0.77]])
    z = np.random.default_rng(1913).standard_normal((100, 1))
    structure = NoiseStructure(Q=np.zeros((3, 3)), R=[[0.79]])
    with pytest.raises(ModelError, match="no free parameters"):
        estimate(model, z, method=method, Q0=np.eye(3), R0=np.eye(1), structure=structure)


def test_diverged_runs_of_a_batch_overflow_silently_into_nan():
    """A batch of random-walk logs the 3-OM diverges on: NaN results and a DivergenceWarning,
    no overflow RuntimeWarning from evaluating the runaway parameters."""
    F = np.array([[1.0, 1.0, 0.0], [0.0, 1.0, 1.0], [0.0, 0.0, 1.0]])
    H = np.array([[0.89, -0.69, -0.2], [-0.55, 1.14, 1.1], [0.68, 0.69, -1.63]])
    rng = np.random.default_rng(15656)
    z = lfilter([1.0], [1.0, -1.0], rng.standard_normal((5, 31, 3)), axis=1)
    z = z + rng.standard_normal((5, 31, 3))
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)
        with pytest.warns(DivergenceWarning, match="diverged"):
            result = estimate(LinearModel(F, H), z, method="threeom", Q0=np.eye(3), R0=np.eye(3))
    assert np.all(np.isnan(result.Q[result.diverged]))


def test_rank_rtol_of_the_wrong_type_is_named():
    model = LinearModel([[0.5]], [[1.0]])
    z = np.random.default_rng(0).standard_normal((3, 200, 1))
    with pytest.raises(ModelError, match="rank_rtol must be a number"):
        estimate(model, z, Q0=[[1.0]], R0=[[1.0]], rank_rtol="x")


def test_an_indefinite_single_basis_matrix_gives_exactly_zero():
    """Q = c B with B indefinite: c = 0 is the only PSD point (there is no interior), and the
    answer is exactly that, not ADMM's -1e-9."""
    F = np.array([[1.0, 0.57, 0.31], [-0.11, 0.38, -1.01], [0.54, -0.91, -0.19]])
    H = F[:2].copy()
    rng = np.random.default_rng(275)
    z = lfilter([1.0], [1.0, -0.99], rng.standard_normal((30, 2)), axis=0)
    z = z + rng.standard_normal((1, 2))
    B = np.array([[0.2, -1.45, -0.35], [-1.45, 1.8, 0.95], [-0.35, 0.95, 0.3]])
    assert np.linalg.eigvalsh(B)[0] < 0
    Q0 = np.array([[0.07, 0.11, -0.074], [0.11, 0.701, -0.427], [-0.074, -0.427, 0.329]])
    R0 = np.array([[0.886, 0.308], [0.308, 0.166]])
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        result = estimate(LinearModel(F, H), z, Q0=Q0, R0=R0, structure=NoiseStructure(Q=B[None]))
    assert np.all(result.Q == 0.0) and result.on_boundary
    _assert_psd(result.R, "R")


def test_an_indefinite_recursive_estimate_is_moved_onto_the_cone_and_said_so():
    """3-OM with fixed diagonal entries: the recursion can end indefinite; the result is
    PSD, flagged on the boundary, with an IndefiniteEstimateWarning and a note."""
    F = np.array([[0.495, 0.553], [-0.226, -0.235]])
    H = np.array([[0.51, 1.1], [1.23, -0.49]])
    z = np.random.default_rng(65535).standard_normal((4, 85, 2))
    known = np.array([[2.0, np.nan], [np.nan, np.nan]])
    structure = NoiseStructure(Q=known, R=known)
    Q0 = np.array([[0.993, 0.019], [0.019, 0.946]])
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", category=ShortLogWarning)
        with pytest.warns(IndefiniteEstimateWarning, match="moved onto the PSD cone"):
            result = estimate(
                LinearModel(F, H), z, method="threeom", Q0=Q0, R0=np.eye(2), structure=structure
            )
    for run in range(4):
        _assert_psd(result.Q[run], f"Q[{run}]")
        _assert_psd(result.R[run], f"R[{run}]")
        assert result.Q[run, 0, 0] == 2.0 and result.R[run, 0, 0] == 2.0
    assert np.any(result.on_boundary) and "moved onto the PSD cone" in result.notes[0]


def test_a_hundred_state_full_q_is_refused_without_building_every_candidate():
    """n = 100, one output, full Q: the counting bound refuses it; the candidate fixes
    (drop one noise input) are not built when they cannot pass (that took 38 GB)."""
    import tracemalloc

    rng = np.random.default_rng(0)
    model = LinearModel(np.diag(rng.uniform(-0.9, 0.9, 100)), rng.standard_normal((1, 100)))
    tracemalloc.start()
    try:
        with pytest.raises(IdentifiabilityError, match="At most n\\*p"):
            estimate(model, rng.standard_normal((1000, 1)), Q0=np.eye(100), R0=np.eye(1))
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < 2**30  # the one full basis (0.4 GB) and nothing per candidate


def test_a_full_structure_too_big_to_build_is_refused_with_its_size():
    model = LinearModel(np.eye(200) * 0.5, np.ones((1, 200)))
    with pytest.raises(ModelError, match=r"full 200 x 200 Q has 20100 parameters.*GiB"):
        z = np.random.default_rng(0).standard_normal((1000, 1))
        estimate(model, z, filter_gain=np.zeros((200, 1)))
