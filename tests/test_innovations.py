import control
import numpy as np
import pytest
import scipy.linalg
from filterpy.kalman import KalmanFilter
from hypothesis import given

from filterpy_noisecov import (
    CovarianceError,
    DataError,
    DimensionError,
    LinearModel,
    ModelError,
    UnstableFilterError,
    innovations,
    simulate,
    steady_state_gain,
)
from filterpy_noisecov.testing import strategies as nst

from .helpers import readonly_copy


@given(nst.problems(gains=("steady-state",)))
def test_steady_state_gain_matches_scipy_and_control(problem):
    model = problem.model
    gain = steady_state_gain(model, problem.Q, problem.R)
    GQG = model.G @ problem.Q @ model.G.T
    P = scipy.linalg.solve_discrete_are(model.F.T, model.H.T, GQG, problem.R)
    assert np.allclose(gain.prior_covariance, P, rtol=1e-8, atol=1e-10)
    # control.dlqe checks G Q G^T for exact symmetry, which round-off breaks for a
    # general G: pass the (symmetrised) product with G = I instead.
    GQG_sym = 0.5 * (GQG + GQG.T)
    L_ctrl, P_ctrl, _ = control.dlqe(model.F, np.eye(model.n_states), model.H, GQG_sym, problem.R)
    assert np.allclose(gain.predictor_gain, L_ctrl, rtol=1e-7, atol=1e-9)
    assert np.allclose(gain.prior_covariance, P_ctrl, rtol=1e-7, atol=1e-9)
    S = model.H @ P @ model.H.T + problem.R
    assert np.allclose(gain.filter_gain, P @ model.H.T @ np.linalg.inv(S), rtol=1e-8, atol=1e-10)
    assert np.allclose(gain.innovation_covariance, S)
    assert np.allclose(
        gain.posterior_covariance, P - gain.filter_gain @ S @ gain.filter_gain.T, atol=1e-10
    )


def _filterpy_innovations(model, z, L, u, x0):
    kf = KalmanFilter(dim_x=model.n_states, dim_z=model.n_outputs, dim_u=model.n_inputs)
    kf.F, kf.H, kf.K = model.F.copy(), model.H.copy(), L.copy()
    if model.n_inputs:
        kf.B = model.B.copy()
    kf.x = x0.reshape(-1, 1).copy()
    out = np.empty_like(z)
    for k in range(z.shape[0]):
        kf.update_steadystate(z[k])
        out[k] = kf.y[:, 0]
        if model.n_inputs:
            kf.predict_steadystate(u[k].reshape(-1, 1))
        else:
            kf.predict_steadystate()
    return out


@given(nst.problems(max_states=4, max_outputs=3))
def test_innovations_equal_a_filterpy_steady_state_loop(problem):
    model = problem.model
    rng = np.random.default_rng(0)
    z = simulate(model, problem.Q, problem.R, 300, rng=1)
    x0 = rng.standard_normal(model.n_states)
    want = _filterpy_innovations(model, z, problem.filter_gain, None, x0)
    got = innovations(model, z, filter_gain=problem.filter_gain, x0=x0)
    assert np.allclose(got, want, rtol=1e-9, atol=1e-9 * np.abs(want).max())


def test_innovations_with_known_inputs_match_filterpy():
    rng = np.random.default_rng(3)
    model = LinearModel([[0.9, 0.2], [0.0, 0.7]], [[1.0, 0.0]], B=[[0.0], [1.0]])
    u = rng.standard_normal((200, 1))
    z = simulate(model, np.eye(2) * 0.1, [[0.5]], 200, inputs=u, rng=4)
    L = steady_state_gain(model, np.eye(2) * 0.1, [[0.5]]).filter_gain
    x0 = np.array([1.0, -1.0])
    want = _filterpy_innovations(model, z, L, u, x0)
    got = innovations(model, z, filter_gain=L, inputs=u, x0=x0)
    assert np.allclose(got, want, rtol=1e-10, atol=1e-12)


def test_inputs_cancel_exactly_with_feedthrough():
    """With D != 0 the innovations of the forced system equal the unforced ones."""
    rng = np.random.default_rng(5)
    B, D = np.array([[1.0], [0.5]]), np.array([[2.0]])
    forced = LinearModel([[0.9, 0.2], [0.0, 0.7]], [[1.0, 1.0]], B=B, D=D)
    free = LinearModel(forced.F, forced.H)
    u = rng.standard_normal((500, 1))
    z_f, x_f = simulate(forced, np.eye(2) * 0.1, [[0.5]], 500, inputs=u, rng=6, return_states=True)
    z_0 = simulate(free, np.eye(2) * 0.1, [[0.5]], 500, rng=6)
    L = steady_state_gain(free, np.eye(2) * 0.1, [[0.5]]).filter_gain
    # same noise draws: the difference is the deterministic response to u
    e_forced = innovations(forced, z_f, filter_gain=L, inputs=u)
    e_free = innovations(free, z_0, filter_gain=L)
    assert np.allclose(e_forced, e_free, atol=1e-10)
    assert x_f.shape == (500, 2)


def test_batched_innovations_equal_per_run():
    model = LinearModel([[0.9]], [[1.0]])
    z = simulate(model, 0.5, 1.0, 100, n_runs=4, rng=7)
    x0 = np.arange(4.0)[:, None]
    batch = innovations(model, z, filter_gain=[[0.2]], x0=x0)
    for r in range(4):
        assert np.allclose(batch[r], innovations(model, z[r], filter_gain=[[0.2]], x0=x0[r]))


def test_innovations_do_not_touch_inputs():
    model = LinearModel([[0.9]], [[1.0]])
    z = readonly_copy(simulate(model, 0.5, 1.0, 50, rng=0))
    L = readonly_copy([[0.3]])
    x0 = readonly_copy([1.0])
    before = z.copy()
    innovations(model, z, filter_gain=L, x0=x0)
    assert np.array_equal(z, before)


@pytest.mark.parametrize(
    ("call", "error", "message"),
    [
        (
            lambda m: innovations(m, np.ones((10, 2)), filter_gain=[[0.1]]),
            DimensionError,
            r"measurements has shape \(10, 2\) but should be \(n_samples, 1\)",
        ),
        (
            lambda m: innovations(m, np.ones((10, 1)), filter_gain=[[0.1, 0.2]]),
            DimensionError,
            r"filter_gain has shape \(1, 2\) but should be \(1, 1\)",
        ),
        (
            lambda m: innovations(m, np.ones((10, 1)), filter_gain=[[-2.0]]),
            UnstableFilterError,
            r"rho\(F - K_p H\) = 2.7 >= 1",
        ),
        (
            lambda m: innovations(m, [[1.0], [np.inf]], filter_gain=[[0.1]]),
            DataError,
            "1 infinite value",
        ),
        (
            lambda m: innovations(m, np.ones((10, 1)), filter_gain=[[0.1]], x0=[1.0, 2.0]),
            DimensionError,
            r"x0 has shape \(2,\) but should be \(1,\)",
        ),
        (
            lambda m: innovations(
                m, np.ones((10, 1)), filter_gain=[[0.1]], inputs=np.ones((10, 1))
            ),
            DimensionError,
            "the model has no known inputs",
        ),
        (
            lambda m: steady_state_gain(m, [[-1.0]], [[1.0]]),
            CovarianceError,
            "Q must be positive semidefinite but its smallest eigenvalue is -1",
        ),
        (
            lambda m: steady_state_gain(m, [[1.0]], [[0.0]]),
            CovarianceError,
            "R must be positive definite",
        ),
        (
            lambda m: steady_state_gain(m, [[1.0, 0.0]], [[1.0]]),
            DimensionError,
            r"Q has shape \(1, 2\) but should be \(1, 1\)",
        ),
    ],
)
def test_innovation_errors(seed_model, call, error, message):
    with pytest.raises(error, match=message):
        call(seed_model)


def test_inputs_required_when_model_has_them():
    model = LinearModel([[0.9]], [[1.0]], B=[[1.0]])
    with pytest.raises(DimensionError, match=r"1 known input\(s\) \(B/D\) but inputs is None"):
        innovations(model, np.ones((10, 1)), filter_gain=[[0.1]])
    with pytest.raises(DimensionError, match=r"inputs has shape \(9, 1\) but measurements"):
        innovations(model, np.ones((10, 1)), filter_gain=[[0.1]], inputs=np.ones((9, 1)))


def test_non_symmetric_guess_is_refused(two_state):
    model, Q, R = two_state
    with pytest.raises(CovarianceError, match="Q is not symmetric"):
        steady_state_gain(model, Q + np.array([[0.0, 0.1], [0.0, 0.0]]), R)


def test_continuous_model_is_refused():
    model = LinearModel([[-1.0]], [[1.0]], dt=0)
    with pytest.raises(ModelError, match=r"model.dt = 0 \(continuous time\)"):
        innovations(model, np.ones((10, 1)), filter_gain=[[0.1]])
    with pytest.raises(ModelError, match="continuous time"):
        steady_state_gain(model, 1.0, 1.0)


def test_undetectable_unstable_mode_has_no_gain():
    model = LinearModel(np.diag([1.2, 0.5]), [[0.0, 1.0]])
    with pytest.raises(ModelError, match="no stabilising steady-state Kalman gain"):
        steady_state_gain(model, np.eye(2), [[1.0]])


def test_missing_measurements_have_no_innovation_and_do_not_correct():
    model = LinearModel([[0.9]], [[1.0]])
    e = innovations(model, [[1.0], [np.nan], [1.0]], filter_gain=[[0.5]])
    # x[1|0] = 0.9 * 0.5 = 0.45; no update at step 1, so x[2|1] = 0.9 * 0.45 = 0.405
    assert e[0, 0] == 1.0 and np.isnan(e[1, 0])
    np.testing.assert_allclose(e[2, 0], 1.0 - 0.405)
