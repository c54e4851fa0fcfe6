"""Missing measurements in every input format and at every entry point.

NaN rows, NaN entries of a partly observed vector, masked entries, ``None`` steps of a
list of columns, ``None`` entries of a column, a filterpy ``Saver`` filled with
``update(None)`` steps and an ``(N, p, 1)`` column array all become the same NaN array
(never a number), the estimator decides whether it takes gaps (maximum likelihood does),
infinities are refused, and tuning never touches the caller's filter or data.
"""

import copy
import json

import control
import numpy as np
import pytest
from filterpy.common import Saver
from filterpy.kalman import KalmanFilter

from filterpy_noisecov import (
    LinearModel,
    estimate,
    estimate_statespace,
    simulate,
    tune,
)
from filterpy_noisecov._files import read_data
from filterpy_noisecov._validation import (
    as_float_array,
    as_time_series,
    batch_size,
    check_informative,
)
from filterpy_noisecov.adapters._logs import as_measurement_log, start_of_log
from filterpy_noisecov.adapters.control import model_from_statespace
from filterpy_noisecov.cli import main
from filterpy_noisecov.diagnostics import whiteness
from filterpy_noisecov.estimators._registry import Estimator, Options, register, unregister
from filterpy_noisecov.exceptions import DataError, FileFormatError

SCALAR = LinearModel([[0.9]], [[1.0]])
Q_TRUE, R_TRUE = 0.5, 1.0
TWO_OUTPUTS = LinearModel([[0.9]], [[1.0], [0.5]])


def scalar_log(n, missing, seed):
    rng = np.random.default_rng(seed)
    z = simulate(SCALAR, Q_TRUE, R_TRUE, n, rng=rng)
    gaps = rng.random(n) < missing
    return z, gaps


@pytest.fixture(scope="module")
def partial_log():
    """A two-output log with whole missing steps and single missing entries."""
    rng = np.random.default_rng(11)
    z = simulate(TWO_OUTPUTS, 0.5, np.diag([1.0, 0.3]), 60, rng=rng)
    z[[0, 7, 8, 30]] = np.nan  # whole steps, one of them the first
    z[[3, 12, 40], [1, 0, 1]] = np.nan  # single entries of a partly observed vector
    return z


def formats(z):
    """The same log with gaps in each input format (name, value)."""
    missing = np.isnan(z)
    masked = np.ma.masked_array(np.where(missing, 0.0, z), mask=missing)  # zeros hidden
    columns: list[object] = []  # None for a missing step, None entries in a partial column
    rows: list[object] = []
    masked_columns = []
    for row, m in zip(z, missing, strict=True):
        entries = [None if gap else float(v) for v, gap in zip(row, m, strict=True)]
        columns.append(None if m.all() else np.array([[e] for e in entries]))
        rows.append(None if m.all() else entries)
        masked_columns.append(np.ma.masked_array(np.where(m, 1e300, row), mask=m).reshape(-1, 1))
    return [
        ("NaN array", z.copy()),
        ("masked array", masked),
        ("columns with None steps and entries", columns),
        ("rows with None", rows),
        ("masked columns", masked_columns),
        ("(N, p, 1) array with NaN", z[:, :, None].copy()),
        ("tuple of columns", tuple(np.array(r).reshape(-1, 1) for r in z)),
    ]


@pytest.mark.parametrize("index", range(7))
def test_every_format_reads_as_the_same_nan_array(partial_log, index):
    name, value = formats(partial_log)[index]
    read = as_time_series(value, "z", 2, channel_name="n_outputs", allow_missing=True)
    np.testing.assert_array_equal(read, partial_log, err_msg=name)  # NaN where NaN, nothing else
    np.testing.assert_array_equal(as_measurement_log(value, 2), partial_log, err_msg=name)
    assert batch_size(value, 2) is None  # one log, also as a list with None steps


def test_a_masked_entry_is_never_its_hidden_number(partial_log):
    """The data under a mask (0 here) is never used, also for masked items of a list."""
    missing = np.isnan(partial_log)
    hidden = np.ma.masked_array(np.where(missing, 0.0, partial_log), mask=missing)
    assert np.isnan(as_float_array(hidden, "z", allow_missing=True)[missing]).all()
    items = [np.ma.masked_array([0.0, 1.0], mask=[True, False])]
    assert np.isnan(as_float_array(items, "z", allow_missing=True)[0, 0])
    with pytest.raises(DataError, match=r"z\[0\] is a masked array with 1 masked entries"):
        as_float_array(items, "z")  # used to read as 0.0 silently


def test_refusals_name_the_argument_the_step_and_the_fix(partial_log):
    columns = formats(partial_log)[2][1]
    with pytest.raises(DataError, match=r"z\[0\] is None \(a missing step; 4 in all\).*mle"):
        as_time_series(columns, "z", 2, channel_name="n_outputs")
    with pytest.raises(DataError, match=r"first at sample 0\); missing samples are not supported"):
        as_time_series(partial_log, "z", 2, channel_name="n_outputs")
    with pytest.raises(DataError, match=r"known inputs cannot be missing"):
        as_time_series(partial_log, "inputs", 2, channel_name="n_inputs")


@pytest.mark.parametrize(
    "call",
    [
        lambda z: as_time_series(z, "z", 1, channel_name="n_outputs", allow_missing=True),
        lambda z: as_measurement_log(z, 1),
        lambda z: estimate(SCALAR, z, method="mle", Q0=1.0, R0=1.0),
        lambda z: tune(_scalar_filter(), z, method="mle"),
        lambda z: estimate_statespace(control.ss(0.9, 1.0, 1.0, 0.0, dt=1), z, method="mle"),
        lambda z: whiteness(z),
    ],
    ids=["as_time_series", "as_measurement_log", "estimate", "tune", "statespace", "whiteness"],
)
def test_infinity_is_refused_with_the_fix(call):
    z, gaps = scalar_log(100, 0.2, 1)
    z[gaps] = np.nan
    z[41] = -np.inf
    with pytest.raises(DataError, match=r"infinite value.*(NaN|missing)"):
        call(z)


def _scalar_filter(Q0=1.0, R0=1.0, P0=2.0, x0=0.5):
    kf = KalmanFilter(dim_x=1, dim_z=1)
    kf.F, kf.H = np.array([[0.9]]), np.array([[1.0]])
    kf.Q, kf.R = np.array([[Q0]]), np.array([[R0]])
    kf.P, kf.x = np.array([[P0]]), np.array([[x0]])
    return kf


def _saver_of_run(kf, z, gaps, *, save_current=False):
    """Run a copy of ``kf`` over ``z`` with ``update(None)`` at the gaps, saving each step."""
    run = copy.deepcopy(kf)
    saver = Saver(run, save_current=save_current)
    for zk, gap in zip(z, gaps, strict=True):
        run.predict()
        run.update(None if gap else zk)
        saver.save()
    return saver


@pytest.mark.filterwarnings("ignore::filterpy_noisecov.exceptions.ShortLogWarning")
def test_the_same_mle_estimate_from_every_format_and_entry_point(tmp_path, capsys):
    z, gaps = scalar_log(100, 0.2, 12)
    z_nan = np.where(gaps[:, None], np.nan, z)
    reference = estimate(SCALAR, z_nan, method="mle", Q0=1.0, R0=1.0)
    masked = np.ma.masked_array(np.where(gaps[:, None], 0.0, z), mask=gaps[:, None])
    steps = [None if g else np.array([[v]]) for v, g in zip(z[:, 0], gaps, strict=True)]
    for value in (masked, steps):
        est = estimate(SCALAR, value, method="mle", Q0=1.0, R0=1.0)
        np.testing.assert_allclose([est.Q, est.R], [reference.Q, reference.R], rtol=1e-12)
    sys = control.ss(0.9, 1.0, 1.0, 0.0, dt=1)
    ss = estimate_statespace(sys, masked, method="mle")  # Q0 = R0 = I, stationary start
    assert model_from_statespace(sys).model.n_states == 1
    np.testing.assert_allclose(ss.estimate.Q, reference.Q, rtol=1e-12)
    assert ss.report.after is not None and ss.report.after.has_gaps
    # the command line: empty cells and blank lines of a one-column CSV are missing samples
    model_file = tmp_path / "model.json"
    model_file.write_text(json.dumps({"F": [[0.9]], "H": [[1.0]]}))
    data_file = tmp_path / "data.csv"
    data_file.write_text(
        "z\n"
        + "".join("\n" if g else f"{float(v)!r}\n" for v, g in zip(z[:, 0], gaps, strict=True))
    )
    np.testing.assert_array_equal(read_data(data_file, SCALAR)[0], z_nan)
    out = tmp_path / "est.json"
    assert (
        main(["estimate", str(model_file), str(data_file), "--method", "mle", "--json", str(out)])
        == 0
    )
    observed = int((~gaps).sum())
    assert (
        f"data: {observed} of 100 measured values observed ({100 - observed} missing"
        in capsys.readouterr().out
    )
    payload = json.loads(out.read_text())
    assert payload["data"]["n_observed"] == observed
    np.testing.assert_allclose(payload["Q"], reference.Q, rtol=1e-12)


@pytest.mark.filterwarnings("ignore::filterpy_noisecov.exceptions.ShortLogWarning")
def test_batched_logs_with_gaps_are_estimated_per_run():
    z, gaps = scalar_log(160, 0.2, 3)
    z = np.where(gaps[:, None], np.nan, z).reshape(2, 80, 1)
    both = estimate(SCALAR, z, method="mle", Q0=1.0, R0=1.0)
    first = estimate(SCALAR, z[0], method="mle", Q0=1.0, R0=1.0)
    assert both.Q.shape == (2, 1, 1)
    np.testing.assert_allclose(both.Q[0], first.Q, rtol=1e-9)


def snapshot(obj):
    return copy.deepcopy(obj.__dict__)


def recorded(saver):
    """A copy of what a Saver recorded, key by key."""
    return {key: copy.deepcopy(saver[key]) for key in saver.keys}


def assert_unchanged(obj, before):
    """Every attribute of ``obj`` as in ``before`` (arrays by value, lists item by item)."""
    after = obj.__dict__
    assert set(after) == set(before)
    for key, old in before.items():
        _assert_same(after[key], old, key)


def _assert_same(new, old, key):
    if isinstance(old, np.ndarray):
        assert isinstance(new, np.ndarray) and new.dtype == old.dtype and new.shape == old.shape, (
            key
        )
        if old.dtype.kind == "f":
            assert np.array_equal(new, old, equal_nan=True), key
        else:
            assert all(a is b or a == b for a, b in zip(new.ravel(), old.ravel(), strict=True)), key
    elif isinstance(old, (list, tuple)):
        assert type(new) is type(old) and len(new) == len(old), key
        for a, b in zip(new, old, strict=True):
            _assert_same(a, b, key)
    elif isinstance(old, dict):
        assert new.keys() == old.keys(), key
        for k in old:
            _assert_same(new[k], old[k], f"{key}.{k}")
    elif callable(old) or hasattr(old, "__dict__"):
        assert type(new) is type(old), key
    else:
        assert new == old or (new != new and old != old), key


def test_tune_by_mle_from_a_saver_with_skipped_updates():
    """filterpy's update(None) steps: the Saver stores [[None]] there; tune takes them as
    missing, leaves the filter and the Saver as they were, and finds the truth."""
    z, gaps = scalar_log(500, 0.2, 4)
    kf = _scalar_filter(Q0=2.0, R0=0.3)
    saver = _saver_of_run(kf, z, gaps)
    assert saver.z[int(np.flatnonzero(gaps)[0])].dtype == object  # filterpy's [[None]]
    kf_before, saver_before = snapshot(kf), recorded(saver)
    tuned, report = tune(kf, saver, method="mle")
    assert_unchanged(kf, kf_before)
    _assert_same(recorded(saver), saver_before, "saver")
    se = report.standard_errors
    assert abs(report.estimate.Q[0, 0] - Q_TRUE) < 4 * se[0]
    assert abs(report.estimate.R[0, 0] - R_TRUE) < 4 * se[1]
    assert tuned.Q.shape == (1, 1) and tuned.Q.dtype == np.float64
    after = report.after
    assert after is not None and after.has_gaps
    assert after.n_observed == int((~gaps[-after.n_samples :]).sum())
    assert f"{after.n_observed} of {after.n_samples} innovations observed" in report.summary()


def test_tune_hands_nan_to_the_method_and_mutates_nothing_when_it_fails():
    z, gaps = scalar_log(50, 0.2, 5)
    kf = _scalar_filter()
    saver = _saver_of_run(kf, z, gaps)
    seen = []

    def refuse(model, data, options):
        seen.append(np.array(data.measurements))
        raise DataError("this toy method takes no gaps")

    register(Estimator("_no_gaps", Options, refuse, "a toy that refuses"))
    kf_before, saver_before = snapshot(kf), recorded(saver)
    try:
        with pytest.raises(DataError, match="toy method"):
            tune(kf, saver, method="_no_gaps")
    finally:
        unregister("_no_gaps")
    assert_unchanged(kf, kf_before)
    _assert_same(recorded(saver), saver_before, "saver")
    np.testing.assert_array_equal(seen[0], np.where(gaps[:, None], np.nan, z))


def test_the_start_of_a_saver_whose_first_steps_are_missing():
    z, gaps = scalar_log(30, 0.0, 6)
    gaps[:3] = True
    kf = _scalar_filter(P0=4.0, x0=1.5)
    saver = _saver_of_run(kf, z, gaps, save_current=True)  # record 0: before any predict
    x0, P0 = start_of_log(kf, saver)
    np.testing.assert_array_equal(x0, [1.5])  # the prior of record 0: the filter as it started
    np.testing.assert_array_equal(P0, [[4.0]])
    log = as_measurement_log(saver, 1)
    assert log.shape == (31, 1) and np.isnan(log[:4, 0]).all() and not np.isnan(log[4:]).any()
    later = _saver_of_run(kf, z, gaps)  # without save_current: the first prior is predicted
    x0, P0 = start_of_log(kf, later)
    np.testing.assert_allclose([x0[0], P0[0, 0]], [0.9 * 1.5, 0.81 * 4.0 + 1.0])


def test_control_inputs_cannot_be_missing():
    kf = _scalar_filter()
    kf.B = np.array([[1.0]])
    z, _ = scalar_log(40, 0.0, 8)
    us = [[0.0]] * 40
    us[9] = None
    with pytest.raises(
        DataError,
        match=r"us is missing 1 value\(s\) \(first at step 9\); control inputs cannot be missing",
    ):
        tune(kf, z, us=us, method="mle")
    model = LinearModel([[0.9]], [[1.0]], B=[[1.0]])
    u = np.zeros((40, 1))
    u[3] = np.nan
    with pytest.raises(DataError, match=r"inputs contains 1 NaN.*known inputs cannot be missing"):
        estimate(model, z, inputs=u, method="mle", Q0=1.0, R0=1.0)


def test_data_files_mark_missing_measurements_and_refuse_missing_inputs(tmp_path):
    two = LinearModel([[0.9]], [[1.0], [0.5]])
    with_input = LinearModel([[0.9]], [[1.0]], B=[[1.0]])
    csv = tmp_path / "two.csv"
    csv.write_text("z0,z1\n1.0,\n,2.0\n,\nnan,3\n")
    z, _ = read_data(csv, two)
    np.testing.assert_array_equal(np.isnan(z), [[0, 1], [1, 0], [1, 1], [1, 0]])
    one = tmp_path / "one.csv"
    one.write_text("\n1.0\n\n\n2.0\n\n")  # leading and trailing blank lines are no samples
    np.testing.assert_array_equal(read_data(one, SCALAR)[0][:, 0], [1.0, np.nan, np.nan, 2.0])
    bad = tmp_path / "u.csv"
    bad.write_text("1.0,2.0\n,nan\n")
    with pytest.raises(
        FileFormatError, match=r"line 2, column 2: 'nan' is a missing value in an input column"
    ):
        read_data(bad, with_input)
    npz = tmp_path / "d.npz"
    np.savez(npz, z=np.ones((4, 1)), u=np.array([[0.0], [np.nan], [0.0], [0.0]]))
    with pytest.raises(
        FileFormatError, match=r"u\[1\]\[0\] is NaN.*known inputs cannot be missing"
    ):
        read_data(npz, with_input)
    infinite = tmp_path / "inf.csv"
    infinite.write_text("1.0,\ninf,2.0\n")
    with pytest.raises(FileFormatError, match=r"line 2, column 1: 'inf' is inf"):
        read_data(infinite, two)


def test_a_partly_observed_vector_through_tune_reaches_the_method(partial_log):
    """A two-output filter: None entries of a column reach the method as NaN entries."""
    kf = KalmanFilter(dim_x=1, dim_z=2)
    kf.F, kf.H = np.array([[0.9]]), np.array([[1.0], [0.5]])
    kf.Q, kf.R = np.eye(1), np.eye(2)
    seen = []

    def record(model, data, options):
        seen.append(np.array(data.measurements))
        raise DataError("recorded")

    register(Estimator("_record", Options, record, "records its data"))
    try:
        for _, value in formats(partial_log):
            with pytest.raises(DataError, match="recorded"):
                tune(kf, value, method="_record", r_structure="diagonal")
    finally:
        unregister("_record")
    for got in seen:
        np.testing.assert_array_equal(got, partial_log)


def test_a_dead_sensor_is_found_among_missing_samples():
    z = np.random.default_rng(9).standard_normal((50, 2))
    z[0] = np.nan
    z[1:, 1] = 3.0
    z[10, 1] = np.nan
    with pytest.raises(
        DataError, match=r"output 1 of z is constant \(3\) over all its 48 observed"
    ):
        check_informative(z, "z")
    z[:, 1] = np.nan
    with pytest.raises(DataError, match=r"output 1 of z has no observed sample \(all 50 are"):
        check_informative(z, "z")
    z[:, 1] = np.random.default_rng(10).standard_normal(50)
    z[::3, 1] = np.nan
    check_informative(z.reshape(2, 25, 2), "z")  # working sensors with gaps pass, also batched
