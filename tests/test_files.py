"""The file readers behind ``noisecov estimate``: bad and hostile files give one-line errors.

Every bad file is written into ``tmp_path`` (all tiny: size bombs carry a hand-made
header, and the zip bomb is checked against a lowered limit), then read twice: by
the reader, which must raise exactly :class:`FileFormatError`, and by the command
line, which must exit with code 2 and one ``noisecov: ...`` line on stderr.
"""

from __future__ import annotations

import io
import json
import re
import zipfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest
from numpy.lib import format as npy_format

from filterpy_noisecov import LinearModel
from filterpy_noisecov import _files as files
from filterpy_noisecov.cli import build_parser, main
from filterpy_noisecov.exceptions import FileFormatError
from filterpy_noisecov.testing.internals import read_data, read_model

PLAIN = {"F": [[0.9]], "H": [[1.0]]}
WITH_INPUT = {"F": [[0.9]], "H": [[1.0]], "B": [[1.0]]}
GOOD_CSV = "z0\n" + "".join(f"{0.1 * k:.1f}\n" for k in range(20))
MISSING = object()  # content sentinel: do not create the file
DIRECTORY = object()  # content sentinel: create a directory under the file's name


def model_json(**keys: object) -> str:
    return json.dumps(PLAIN | keys)


def npy_bytes(array: np.ndarray) -> bytes:
    buffer = io.BytesIO()
    np.save(buffer, array, allow_pickle=array.dtype.hasobject)
    return buffer.getvalue()


def npy_header(shape: tuple[int, ...], descr: str = "<f8", payload: bytes = b"") -> bytes:
    """An NPY file whose header declares ``shape`` but which holds only ``payload``."""
    buffer = io.BytesIO()
    npy_format.write_array_header_1_0(
        buffer, {"descr": descr, "fortran_order": False, "shape": shape}
    )
    return buffer.getvalue() + payload


def npz_bytes(**members: bytes | np.ndarray) -> bytes:
    """A deflated zip of NPY members (raw bytes are stored as given)."""
    buffer = io.BytesIO()
    with zipfile.ZipFile(buffer, "w", compression=zipfile.ZIP_DEFLATED) as archive:
        for name, value in members.items():
            data = value if isinstance(value, bytes) else npy_bytes(np.asarray(value))
            archive.writestr(f"{name}.npy", data)
    return buffer.getvalue()


def npy_version(major: int) -> bytes:
    return npy_format.magic(major, 0) + b"\x00" * 8


Z10 = np.arange(10.0)[:, None]
BIG_INT = "1" + "0" * 400  # a JSON integer beyond float64


@dataclass(frozen=True)
class Case:
    id: str
    kind: str  # "model" or "data"
    name: str  # file name in tmp_path
    content: object  # str, bytes, MISSING or DIRECTORY
    match: str  # regex the message must contain
    model: dict[str, object] = field(default_factory=lambda: PLAIN)  # for data cases
    limits: dict[str, int] = field(default_factory=dict)  # lowered _files limits


def model_case(
    id: str, content: object, match: str, name: str = "model.json", **kw: object
) -> Case:
    return Case(id, "model", name, content, match, **kw)


def data_case(id: str, name: str, content: object, match: str, **kw: object) -> Case:
    return Case(id, "data", name, content, match, **kw)


MODEL_CASES = [
    # 1. values that are not numeric matrices
    model_case(
        "Q0 string", model_json(Q0="abc"), r"Q0 must be a numeric matrix .* the string 'abc'"
    ),
    model_case("R0 dict", model_json(R0={"a": 1}), r"R0 must be a numeric matrix .* an object"),
    model_case(
        "filter_gain ragged",
        model_json(filter_gain=[[0.1], [0.2, 0.3]]),
        r"filter_gain is ragged: filter_gain\[1\] has 2 entries but filter_gain\[0\] has 1",
    ),
    model_case(
        "F ragged depth", model_json(F=[[0.9], 0.5]), r"F is ragged: F\[1\] is a number but F\[0\]"
    ),
    model_case("H null", model_json(H=[[None]]), r"H\[0\]\[0\] is null"),
    model_case("G boolean", model_json(G=[[True]]), r"G\[0\]\[0\] is the boolean true"),
    model_case(
        "B string entry", model_json(B=[["1.0"]]), r"B must be .* B\[0\]\[0\] is the string '1.0'"
    ),
    model_case("D object entry", model_json(D=[[{"x": 1}]]), r"D\[0\]\[0\] is an object"),
    model_case("Q0 top-level null", model_json(Q0=None), r"Q0 must be a numeric matrix .* null"),
    model_case("Q0 4-D", model_json(Q0=[[[[1.0]]]]), r"Q0 has more than 2 levels of nested lists"),
    model_case("F 4-D", model_json(F=[[[[0.9]]]]), r"F has more than 3 levels of nested lists"),
    model_case(
        "100 000 deep",
        '{"F": ' + "[" * 100_000 + "]" * 100_000 + ', "H": [[1.0]]}',
        r"nested too deeply",
    ),
    model_case("Q0 1e400", '{"F": [[0.9]], "H": [[1.0]], "Q0": [[1e400]]}', r"Q0\[0\]\[0\] is inf"),
    model_case("F huge integer", f'{{"F": [[{BIG_INT}]], "H": [[1.0]]}}', r"F\[0\]\[0\] is inf"),
    model_case("R0 NaN", '{"F": [[0.9]], "H": [[1.0]], "R0": [[NaN]]}', r"R0\[0\]\[0\] is nan"),
    model_case("H -Infinity", '{"F": [[0.9]], "H": [[-Infinity]]}', r"H\[0\]\[0\] is -inf"),
    model_case("dt string", model_json(dt="fast"), r"dt must be a number .* the string 'fast'"),
    model_case("dt boolean", model_json(dt=True), r"dt must be a number .* the boolean true"),
    model_case(
        "duplicate key", '{"F": [[0.9]], "F": [[0.5]], "H": [[1.0]]}', r"key 'F' appears twice"
    ),
    # 2. alternatives given together
    model_case(
        "filter_gain and Q0",
        model_json(filter_gain=[[0.2]], Q0=[[1.0]]),
        r"filter_gain and Q0 are alternatives",
    ),
    model_case(
        "filter_gain and R0",
        model_json(filter_gain=[[0.2]], R0=[[1.0]]),
        r"filter_gain and R0 are alternatives",
    ),
    # 6. and other whole-file problems
    model_case("directory", DIRECTORY, r"model file .* is a directory"),
    model_case("missing", MISSING, r"model file .* does not exist"),
    model_case("empty JSON", "", r"is empty \(0 bytes\)"),
    model_case("not UTF-8", b"\xff\xfe{}", r"cannot read .* as JSON: not UTF-8 text"),
    model_case("not JSON", "not json", r"cannot read .* as JSON"),
    model_case("JSON list", "[1, 2]", r"must hold a JSON object"),
    model_case("JSON too big", model_json(), r"limit", limits={"MAX_JSON_BYTES": 10}),
    # NPZ models: the same checks on arrays
    model_case(
        "NPZ text", npz_bytes(F=np.array([["a"]]), H=[[1.0]]), r"array 'F' holds text", "m.npz"
    ),
    model_case(
        "NPZ complex",
        npz_bytes(F=[[0.9]], H=[[1.0]], Q0=np.array([[1 + 1j]])),
        r"array 'Q0' holds complex numbers",
        "m.npz",
    ),
    model_case(
        "NPZ boolean",
        npz_bytes(F=[[0.9]], H=np.array([[True]])),
        r"array 'H' holds booleans",
        "m.npz",
    ),
    model_case(
        "NPZ size bomb",
        npz_bytes(F=npy_header((10**12, 1)), H=[[1.0]]),
        r"array 'F' declares shape \(1000000000000, 1\)",
        "m.npz",
    ),
    model_case(
        "NPZ dt vector",
        npz_bytes(F=[[0.9]], H=[[1.0]], dt=np.array([1.0, 2.0])),
        r"dt must be one number",
        "m.npz",
    ),
    model_case(
        "NPZ unknown key", npz_bytes(F=[[0.9]], H=[[1.0]], X=[1.0]), r"unknown key", "m.npz"
    ),
]


def zip_bomb() -> bytes:
    """4 MiB of zeros as 'z' (deflates to a few KiB); refused under a 1 MiB limit."""
    return npz_bytes(z=np.zeros((2**19, 1)))


DATA_CASES = [
    # 3. arrays of the wrong kind
    data_case(
        "NPZ strings", "d.npz", npz_bytes(z=np.array(["1.0", "2.0"])), r"array 'z' holds text"
    ),
    data_case(
        "NPY structured",
        "d.npy",
        npy_bytes(np.zeros(3, dtype=[("a", "f8"), ("b", "f8")])),
        r"structured",
    ),
    data_case(
        "NPY object", "d.npy", npy_bytes(np.array([{"a": 1}], dtype=object)), r"without pickle"
    ),
    data_case("NPY empty file", "d.npy", b"", r"is empty \(0 bytes\)"),
    data_case("NPZ empty file", "d.npz", b"", r"is empty \(0 bytes\)"),
    data_case("NPY 0 rows", "d.npy", npy_bytes(np.zeros((0, 1))), r"holds no samples"),
    data_case("NPZ 0 rows", "d.npz", npz_bytes(z=np.zeros((0, 1))), r"holds no samples"),
    data_case(
        "NPY complex",
        "d.npy",
        npy_bytes(Z10 + 1j),
        r"holds complex numbers .*take the real part yourself",
    ),
    data_case(
        "NPZ complex u",
        "d.npz",
        npz_bytes(z=Z10, u=Z10 * 1j),
        r"array 'u' holds complex numbers",
        model=WITH_INPUT,
    ),
    # 4. size bombs and truncated files
    data_case(
        "NPY size bomb",
        "d.npy",
        npy_header((10**12, 1), payload=bytes(1024)),
        r"declares shape \(1000000000000, 1\) of float64: 7\.28 TiB.*limit of 2 GiB",
    ),
    data_case(
        "NPY truncated",
        "d.npy",
        npy_header((100, 1), payload=bytes(80)),
        r"truncated: .* 800 bytes .* only 80",
    ),
    data_case("NPY not NPY", "d.npy", b"1.0,2.0\n", r"is not an NPY file"),
    data_case("NPY version 9", "d.npy", npy_version(9), r"NPY format version 9\.0"),
    data_case(
        "NPZ zip bomb",
        "d.npz",
        zip_bomb(),
        r"array 'z' decompresses to 4 MiB .* limit of 1 MiB",
        limits={"MAX_DATA_BYTES": 2**20},
    ),
    data_case(
        "NPZ header bomb",
        "d.npz",
        npz_bytes(z=npy_header((10**12, 1))),
        r"array 'z' declares shape \(1000000000000, 1\)",
    ),
    data_case(
        "NPZ truncated member",
        "d.npz",
        npz_bytes(z=npy_header((100, 1), payload=bytes(80))),
        r"array 'z' is truncated",
    ),
    data_case("NPZ not a zip", "d.npz", b"hello", r"cannot read .* as NPZ"),
    data_case("NPZ without z", "d.npz", npz_bytes(u=Z10), r"must hold an array named 'z'"),
    # shapes that do not fit the model
    data_case("NPZ z 4-D", "d.npz", npz_bytes(z=np.zeros((2, 3, 4, 1))), r"shape \(2, 3, 4, 1\)"),
    data_case("NPZ z 0-D", "d.npz", npz_bytes(z=np.float64(1.0)), r"'z' has shape \(\)"),
    data_case("NPY 2 columns", "d.npy", npy_bytes(np.zeros((10, 2))), r"shape \(10, 2\)"),
    data_case(
        "NPZ u rows",
        "d.npz",
        npz_bytes(z=Z10, u=Z10[:9]),
        r"'u' has 9 samples but 'z' has 10",
        model=WITH_INPUT,
    ),
    data_case("NPZ u, no inputs", "d.npz", npz_bytes(z=Z10, u=Z10), r"no known inputs"),
    data_case(
        "NPZ missing u", "d.npz", npz_bytes(z=Z10), r"needs the inputs as 'u'", model=WITH_INPUT
    ),
    data_case("NPY with inputs", "d.npy", npy_bytes(Z10), r"outputs only", model=WITH_INPUT),
    # 5. non-finite values
    data_case(
        "NPY inf",
        "d.npy",
        npy_bytes(np.where(np.arange(10)[:, None] == 3, np.inf, Z10)),
        r"z\[3\]\[0\] is inf",
    ),
    data_case(
        "NPZ u -inf",
        "d.npz",
        npz_bytes(z=Z10, u=np.where(np.arange(10)[:, None] == 2, -np.inf, Z10)),
        r"u\[2\]\[0\] is -inf",
        model=WITH_INPUT,
    ),
    data_case("CSV 1e400", "d.csv", "z\n1.0\n1e400\n", r"line 3, column 1: '1e400' is inf"),
    data_case("CSV -inf", "d.csv", "1.0\n-inf\n", r"line 2, column 1: '-inf' is -inf"),
    data_case("CSV 0x10", "d.csv", "0x10\n1.0\n", r"line 1, column 1: '0x10' is not a number"),
    data_case(
        "CSV half header",
        "d.csv",
        "z0,1.0\n1.0,2.0\n",
        r"line 1, column 1: 'z0' is not a number",
        model=WITH_INPUT,
    ),
    data_case(
        "CSV ragged",
        "d.csv",
        "z0,u0\n1.0,2.0\n\n3.0\n",
        r"line 4 has 1 field\(s\) but the model needs 2",
        model=WITH_INPUT,
    ),
    data_case("CSV 2 columns", "d.csv", "1.0,2.0\n", r"line 1 has 2 field\(s\) but .* needs 1"),
    data_case("CSV text row", "d.csv", "z\n1.0\nabc\n", r"line 3, column 1: 'abc' is not a number"),
    data_case("CSV empty field", "d.csv", "1.0,\n", r"line 1, column 2 is empty", model=WITH_INPUT),
    data_case("CSV complex", "d.csv", "1+2j\n", r"'1\+2j' is not a number"),
    data_case("CSV header only", "d.csv", "z0\n\n", r"has no data rows"),
    data_case("CSV empty file", "d.csv", "", r"is empty \(0 bytes\)"),
    data_case("CSV not UTF-8", "d.csv", b"\xff1.0\n", r"not UTF-8 text"),
    data_case("CSV too big", "d.csv", GOOD_CSV, r"limit", limits={"MAX_DATA_BYTES": 64}),
    # 6. paths
    data_case("directory", "d.csv", DIRECTORY, r"data file .* is a directory"),
    data_case("missing", "d.csv", MISSING, r"data file .* does not exist"),
    data_case("wrong suffix", "d.txt", "1.0\n", r"must end in .csv, .npy or .npz"),
]

CASES = MODEL_CASES + DATA_CASES


def write(path: Path, content: object) -> Path:
    if content is DIRECTORY:
        path.mkdir()
    elif isinstance(content, bytes):
        path.write_bytes(content)
    elif isinstance(content, str):
        path.write_text(content, encoding="utf-8")
    return path


def lower_limits(monkeypatch: pytest.MonkeyPatch, case: Case) -> None:
    for name, value in case.limits.items():
        assert hasattr(files, name), name
        monkeypatch.setattr(files, name, value)


@pytest.mark.parametrize("case", CASES, ids=[f"{c.kind}: {c.id}" for c in CASES])
def test_bad_file_raises_one_line_file_format_error(tmp_path, monkeypatch, case):
    path = write(tmp_path / case.name, case.content)
    lower_limits(monkeypatch, case)
    with pytest.raises(FileFormatError, match=case.match) as caught:
        if case.kind == "model":
            read_model(path)
        else:
            read_data(path, LinearModel(**case.model))
    message = str(caught.value)
    assert type(caught.value) is FileFormatError
    assert "\n" not in message and str(path) in message


@pytest.mark.parametrize("case", CASES, ids=[f"{c.kind}: {c.id}" for c in CASES])
def test_cli_estimate_bad_file_exits_2_with_one_line(tmp_path, monkeypatch, capsys, case):
    path = write(tmp_path / case.name, case.content)
    lower_limits(monkeypatch, case)
    if case.kind == "model":
        other = write(tmp_path / "good.csv", GOOD_CSV)
        argv = ["estimate", str(path), str(other)]
    else:
        other = write(tmp_path / "good.json", json.dumps(case.model))
        argv = ["estimate", str(other), str(path)]
    assert main(argv) == 2
    captured = capsys.readouterr()
    assert captured.out == ""
    lines = captured.err.splitlines()
    assert len(lines) == 1 and lines[0].startswith("noisecov: "), captured.err
    assert re.search(case.match, lines[0])


# --- valid files read exactly as before ----------------------------------------------------


def test_valid_csv_reads_as_before(tmp_path):
    plain, with_input = LinearModel(**PLAIN), LinearModel(**WITH_INPUT)
    header = write(tmp_path / "h.csv", "z0, u0\n\n1.0, 2.0\n-3e2,+.5\n\n")
    z, u = read_data(header, with_input)
    np.testing.assert_array_equal(z, [[1.0], [-300.0]])
    np.testing.assert_array_equal(u, [[2.0], [0.5]])
    bare = write(tmp_path / "b.csv", "1.5\r\n2.5\r\n")
    z, u = read_data(bare, plain)
    np.testing.assert_array_equal(z, [[1.5], [2.5]])
    assert u is None and z.dtype == np.float64
    commented = tmp_path / "c.csv"  # numpy.savetxt's default header comment is a header line
    np.savetxt(commented, Z10, delimiter=",", header="z0")
    np.testing.assert_array_equal(read_data(commented, plain)[0], Z10)
    with_nan = write(tmp_path / "n.csv", "nan\n1.0\nNaN\n")  # NaN passes, for the estimators
    np.testing.assert_array_equal(np.isnan(read_data(with_nan, plain)[0][:, 0]), [1, 0, 1])


def test_csv_byte_order_mark_is_not_a_header(tmp_path):
    # Spreadsheets write a UTF-8 BOM; "\ufeff1.0" used to be dropped as a header.
    bom = write(tmp_path / "bom.csv", "\ufeff1.0\n2.0\n")
    np.testing.assert_array_equal(read_data(bom, LinearModel(**PLAIN))[0], [[1.0], [2.0]])


@pytest.mark.parametrize(
    "array",
    [
        Z10,
        Z10[:, 0],
        np.arange(10, dtype=np.int32)[:, None],
        Z10.astype(">f8"),
        np.asfortranarray(np.arange(12.0).reshape(3, 4, 1)),
        np.array([[1.0], [np.nan]]),
        np.arange(10, dtype=np.float32)[:, None],
    ],
    ids=["float64", "1-D", "int32", "big-endian", "3-D Fortran order", "NaN", "float32"],
)
def test_valid_npy_reads_as_numpy_does(tmp_path, array):
    path = tmp_path / "d.npy"
    np.save(path, array)
    z, u = read_data(path, LinearModel(**PLAIN))
    expected = np.load(path).astype(np.float64)
    assert u is None and z.dtype == np.float64 and z.shape == expected.shape
    np.testing.assert_array_equal(z, expected)


@pytest.mark.parametrize("save", [np.savez, np.savez_compressed])
def test_valid_npz_reads_as_numpy_does(tmp_path, save):
    path = tmp_path / "d.npz"
    save(path, z=Z10, u=np.arange(10, dtype=np.int64)[:, None], notes=np.array(["ignored"]))
    z, u = read_data(path, LinearModel(**WITH_INPUT))
    np.testing.assert_array_equal(z, Z10)
    np.testing.assert_array_equal(u, Z10)
    assert u is not None and u.dtype == np.float64


def test_npz_members_not_needed_are_not_read(tmp_path, monkeypatch):
    path = write(tmp_path / "d.npz", npz_bytes(z=Z10, extra=np.zeros((2**19, 1))))
    monkeypatch.setattr(files, "MAX_DATA_BYTES", 2**20)  # the extra member is over it
    z, _ = read_data(path, LinearModel(**PLAIN))
    np.testing.assert_array_equal(z, Z10)


def test_valid_json_and_npz_models_read_as_before(tmp_path):
    keys = {
        "F": [[0.9, 0.1], [0.0, 0.8]],
        "H": [[1, 0]],
        "G": [[1.0], [0.5]],
        "B": [[1.0], [0.0]],
        "D": [[0.25]],
        "dt": 0.1,
        "Q0": [[2]],
        "R0": 3.0,
    }
    path = write(tmp_path / "m.json", json.dumps(keys))
    model, extras = read_model(path)
    np.testing.assert_array_equal(model.F, keys["F"])
    np.testing.assert_array_equal(model.H, [[1.0, 0.0]])
    np.testing.assert_array_equal(model.G, keys["G"])
    np.testing.assert_array_equal(model.D, keys["D"])
    assert model.dt == 0.1 and model.n_inputs == 1
    assert set(extras) == {"Q0", "R0"}
    np.testing.assert_array_equal(extras["Q0"], [[2.0]])
    np.testing.assert_array_equal(extras["R0"], 3.0)
    assert all(v.dtype == np.float64 for v in extras.values())
    time_varying = write(tmp_path / "tv.json", model_json(H=[[[1.0]], [[0.5]]], dt=None))
    tv_model, _ = read_model(time_varying)
    assert tv_model.n_steps == 2 and tv_model.dt is None
    npz = tmp_path / "m.npz"
    np.savez(npz, F=[[0.9]], H=[[1.0]], filter_gain=[[0.2]], dt=0.5)
    model, extras = read_model(npz)
    assert model.dt == 0.5 and set(extras) == {"filter_gain"}
    np.testing.assert_array_equal(extras["filter_gain"], [[0.2]])


# --- demo --seed ----------------------------------------------------------------------------


@pytest.mark.parametrize("seed", ["-1", "1.5", "x"])
def test_demo_seed_must_be_a_non_negative_integer(capsys, seed):
    with pytest.raises(SystemExit) as caught:
        main(["demo", "--runs", "2", "--seed", seed])
    assert caught.value.code == 2
    err = capsys.readouterr().err
    assert f"argument --seed: expected an integer >= 0, got {seed!r}" in err
    assert "Traceback" not in err


def test_demo_seed_zero_is_accepted():
    assert build_parser().parse_args(["demo", "--seed", "0"]).seed == 0
