import numpy as np
import pytest
from hypothesis import given

from filterpy_noisecov import (
    DataError,
    DimensionError,
    LinearModel,
    innovations,
    sample_autocovariance,
    simulate,
    steady_state_gain,
    theoretical_autocovariance,
)
from filterpy_noisecov.testing import strategies as nst


def test_sample_autocovariance_definition():
    rng = np.random.default_rng(0)
    e = rng.standard_normal((50, 2))
    C = sample_autocovariance(e, 4, burn_in=5)
    kept = e[5:]
    for j in range(4):
        want = sum(np.outer(kept[k + j], kept[k]) for k in range(len(kept) - j)) / (len(kept) - j)
        assert np.allclose(C[j], want)
    batch = sample_autocovariance(np.stack([e, 2 * e]), 4, burn_in=5)
    assert np.allclose(batch[1], 4 * C)


def test_sample_autocovariance_errors():
    with pytest.raises(
        DataError, match="5 innovations remain after burn_in = 5, fewer than n_lags = 6"
    ):
        sample_autocovariance(np.ones((10, 1)), 6, burn_in=5)
    with pytest.raises(DimensionError, match="n_lags must be a positive integer"):
        sample_autocovariance(np.ones((10, 1)), 0)
    with pytest.raises(DimensionError, match="burn_in must be a non-negative integer"):
        sample_autocovariance(np.ones((10, 1)), 2, burn_in=-1)
    with pytest.raises(DataError, match="innovations contain infinite values"):
        sample_autocovariance(np.array([[1.0], [np.inf], [0.0]]), 2)


def test_sample_autocovariance_averages_over_the_pairs_that_exist():
    e = np.array([[1.0], [np.nan], [3.0], [2.0]])
    C = sample_autocovariance(e, 3)
    np.testing.assert_allclose(C[:, 0, 0], [(1 + 9 + 4) / 3, 3 * 2 / 1, 1 * 3 / 1])


@given(nst.problems(max_states=3, max_outputs=2))
def test_theoretical_autocovariance_matches_brute_force(problem):
    """Population C[j] from the closed form equals the lag-j covariance of the
    stationary joint process (state, estimate error) computed by iteration."""
    model, L = problem.model, problem.filter_gain
    Kp = model.F @ L
    Fbar = model.F - Kp @ model.H
    C = theoretical_autocovariance(model, problem.Q, problem.R, filter_gain=L, n_lags=4)
    # Brute force: propagate P_k to stationarity by plain iteration.
    P = np.zeros((model.n_states,) * 2)
    source = model.G @ problem.Q @ model.G.T + Kp @ problem.R @ Kp.T
    for _ in range(5000):
        P = Fbar @ P @ Fbar.T + source
    cross = P @ model.H.T  # E[eps[k] e[k]^T] (R part below)
    want = [model.H @ cross + problem.R]
    for j in range(1, 4):
        want.append(
            model.H @ np.linalg.matrix_power(Fbar, j) @ cross
            - model.H @ np.linalg.matrix_power(Fbar, j - 1) @ Kp @ problem.R
        )
    assert np.allclose(C, np.array(want), rtol=1e-7, atol=1e-9 * np.abs(want).max())


def test_sample_converges_to_theoretical_autocovariance():
    """Seeded: with N = 2e5 samples the sample C[j] is within 5 standard errors."""
    model = LinearModel([[0.8, 0.3], [-0.2, 0.6]], [[1.0, 0.0], [0.5, 1.0]])
    Q, R = np.array([[0.4, 0.1], [0.1, 0.3]]), np.array([[0.5, 0.2], [0.2, 0.8]])
    L = steady_state_gain(model, Q, R).filter_gain  # optimal gain: white innovations
    n = 200_000
    e = innovations(model, simulate(model, Q, R, n, rng=11), filter_gain=L)
    C_hat = sample_autocovariance(e, 3, burn_in=100)
    C = theoretical_autocovariance(model, Q, R, filter_gain=L, n_lags=3)
    assert np.allclose(C[1:], 0.0, atol=1e-12)  # optimal gain: lags >= 1 vanish
    # For white Gaussian innovations Var(C_hat[j][a, b]) = S_aa S_bb / N (j >= 1),
    # (S_aa S_bb + S_ab^2) / N at lag 0.
    S = C[0]
    se_lag0 = np.sqrt((np.outer(np.diag(S), np.diag(S)) + S**2) / n)
    se_lag = np.sqrt(np.outer(np.diag(S), np.diag(S)) / n)
    assert np.all(np.abs(C_hat[0] - S) < 5 * se_lag0)
    assert np.all(np.abs(C_hat[1:] - C[1:]) < 5 * se_lag)


@pytest.mark.parametrize("burn_in", [0, 37, 600])
def test_streamed_autocovariance_equals_the_direct_one(monkeypatch, burn_in):
    """Chunked filtering (state carried over, lag products across chunk edges) gives the
    same autocovariances as filtering the whole log at once."""
    from filterpy_noisecov.testing.internals import SchurFilter, innovations_module
    from filterpy_noisecov.testing.internals import autocovariance_module as ac

    model = LinearModel([[0.8, 0.3], [-0.2, 0.6]], [[1.0, 0.0], [0.5, 1.0]], B=[[1.0], [0.0]])
    rng = np.random.default_rng(0)
    u = rng.standard_normal((3, 5000, 1))
    z = simulate(model, np.eye(2) * 0.3, np.eye(2) * 0.5, 5000, inputs=u, n_runs=3, rng=1)
    L = steady_state_gain(model, np.eye(2), np.eye(2)).filter_gain
    x0 = np.array([1.0, 2.0])
    schur = SchurFilter(model, L)  # the other realisation, in one piece
    whole = ac.lagged_products(schur.run(z, u, schur.start(x0))[0][..., burn_in:, :], 4)
    monkeypatch.setattr(innovations_module, "CHUNK_ELEMENTS", 300)  # 256-sample chunks: 20
    chunked = ac.streamed_autocovariance(model, z, L, u, x0, 4, burn_in)
    assert np.allclose(chunked, whole, rtol=1e-12, atol=1e-14)
