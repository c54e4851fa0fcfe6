import copy
import pickle

import numpy as np
import pytest

from filterpy_noisecov import (
    CovarianceStructure,
    DimensionError,
    LinearModel,
    ModelError,
    NoiseStructure,
)


def test_model_copies_and_freezes_arrays():
    F = np.array([[0.9, 0.1], [0.0, 0.5]])
    model = LinearModel(F, [[1.0, 0.0]])
    F[0, 0] = 5.0
    assert model.F[0, 0] == 0.9
    with pytest.raises(ValueError, match="read-only"):
        model.F[0, 0] = 1.0
    with pytest.raises(AttributeError):
        model.F = F  # type: ignore[misc]


def test_model_defaults():
    model = LinearModel(np.eye(2), np.ones((1, 2)))
    assert np.array_equal(model.G, np.eye(2))
    assert (model.n_states, model.n_outputs, model.n_noise, model.n_inputs) == (2, 1, 2, 0)
    with_b = LinearModel(np.eye(2), np.ones((1, 2)), B=np.ones((2, 3)))
    assert with_b.D.shape == (1, 3) and not with_b.D.any()
    with_d = LinearModel(np.eye(2), np.ones((1, 2)), D=np.ones((1, 1)))
    assert with_d.B.shape == (2, 1) and not with_d.B.any()


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        (
            {"F": np.ones((2, 3)), "H": np.ones((1, 3))},
            r"F has shape \(2, 3\) but should be square",
        ),
        ({"F": np.eye(2), "H": np.ones((1, 3))}, r"H has shape \(1, 3\) but should be \(any, 2\)"),
        ({"F": np.eye(2), "H": np.ones((1, 2)), "G": np.ones((3, 1))}, r"G has shape \(3, 1\)"),
        ({"F": np.eye(2), "H": np.ones((1, 2)), "B": np.ones((1, 1))}, r"B has shape \(1, 1\)"),
        (
            {"F": np.eye(2), "H": np.ones((1, 2)), "B": np.ones((2, 2)), "D": np.ones((1, 3))},
            r"D has shape \(1, 3\) but should be \(1, 2\)",
        ),
        (
            {"F": np.ones((5, 2, 2)), "H": np.ones((4, 1, 2))},
            r"time-varying matrices disagree on the number of time steps \(F has 5, H has 4\)",
        ),
        (
            {"F": np.ones((5, 2, 2)), "H": np.ones((5, 1, 3))},
            r"H has shape \(5, 1, 3\) but should be",
        ),
        ({"F": [[np.nan]], "H": [[1.0]]}, "F contains 1 NaN"),
        ({"F": [["a"]], "H": [[1.0]]}, "F holds <U1 values; expected real numbers"),
    ],
)
def test_model_shape_errors(kwargs, message):
    with pytest.raises((DimensionError, ModelError, ValueError), match=message):
        LinearModel(**kwargs)


@pytest.mark.parametrize("dt", [-1.0, "x", float("nan")])
def test_model_rejects_bad_dt(dt):
    with pytest.raises(ModelError, match="dt must be None, True, 0 or a positive float"):
        LinearModel([[0.5]], [[1.0]], dt=dt)


def test_model_dt_conventions():
    assert LinearModel([[0.5]], [[1.0]], dt=True).dt is None
    assert LinearModel([[0.5]], [[1.0]], dt=0).is_continuous
    assert LinearModel([[0.5]], [[1.0]], dt=0.1).dt == 0.1


def test_structures():
    s = NoiseStructure(Q="full", R="diagonal").resolve(2, 2)
    assert s.names == ("Q[0,0]", "Q[1,0]", "Q[1,1]", "R[0,0]", "R[1,1]")
    Q, R = s.split(np.array([1.0, 0.5, 2.0, 3.0, 4.0]))
    assert np.array_equal(Q, [[1.0, 0.5], [0.5, 2.0]])
    assert np.array_equal(R, np.diag([3.0, 4.0]))
    known = NoiseStructure(Q=np.array([[np.nan, 0.2], [0.2, np.nan]])).resolve(2, 1)
    assert known.Q.names == ("Q[0,0]", "Q[1,1]")
    assert np.array_equal(known.Q.matrix(np.array([1.0, 2.0])), [[1.0, 0.2], [0.2, 2.0]])
    basis = CovarianceStructure.from_basis(np.ones((1, 2, 2)), "Q", offset=np.eye(2))
    assert np.array_equal(basis.matrix(np.array([2.0])), [[3.0, 2.0], [2.0, 3.0]])
    assert np.allclose(basis.parameters(basis.matrix(np.array([2.0]))), [2.0])


@pytest.mark.parametrize(
    ("spec", "size", "message"),
    [
        ("triangular", 2, "Q structure 'triangular' is not known"),
        (np.array([[np.nan, 1.0], [0.0, np.nan]]), 2, "must be symmetric"),
        (np.ones((2, 3)), 2, r"Q structure has shape \(2, 3\)"),
        (np.ones((2, 2, 2)), 2, "linearly dependent"),
        (np.array([[[0.0, 1.0], [0.0, 0.0]]]), 2, "every Q basis matrix must be symmetric"),
        ("full", 3, None),
        (np.full((3, 3), np.nan), 2, r"Q structure is for 3 x 3 matrices but Q is 2 x 2"),
    ],
)
def test_structure_errors(spec, size, message):
    structure = NoiseStructure(Q=spec)
    if message is None:
        assert structure.resolve(size, 1).Q.n_parameters == 6
        return
    with pytest.raises((DimensionError, ModelError), match=message):
        structure.resolve(size, 1)


def test_time_varying_model():
    from filterpy_noisecov import estimate

    H = np.stack([[[1.0, 0.1 * k]] for k in range(20)])
    model = LinearModel(np.eye(2) * 0.9, H)
    assert model.is_time_varying and model.n_steps == 20 and model.n_outputs == 1
    F_k, H_k, G_k, _, _ = model.at(3)
    assert np.allclose(H_k, [[1.0, 0.3]]) and np.array_equal(F_k, np.eye(2) * 0.9)
    assert np.array_equal(G_k, np.eye(2))
    z = np.random.default_rng(0).standard_normal((20, 1))
    with pytest.raises(ModelError, match="refine=True re-estimates with steady-state gains"):
        estimate(model, z, Q0=np.eye(2), R0=1.0, refine=True)
    same = LinearModel.from_callables(np.eye(2) * 0.9, lambda k: [[1.0, 0.1 * k]], 20)
    assert np.array_equal(same.H, model.H)
    assert "n_steps=20" in repr(model)


@pytest.mark.parametrize("how", ["scalar F", "pickled", "deep-copied"])
def test_a_models_arrays_stay_its_own_and_read_only(how):
    """A scalar F is read into an array of its own (no writeable base behind a read-only
    view), and a model that was pickled or deep-copied keeps read-only arrays."""
    model = LinearModel(0.9, [[1.0]], B=[[0.5]])
    if how == "pickled":
        model = pickle.loads(pickle.dumps(model))
    elif how == "deep-copied":
        model = copy.deepcopy(model)
    for name in "FHGBD":
        array = getattr(model, name)
        assert array.base is None
        with pytest.raises(ValueError, match="read-only"):
            array[...] = 0.0
    assert model.F[0, 0] == 0.9 and model.B[0, 0] == 0.5
