"""``noisecov estimate`` streaming a log from disk: ``.npy`` memory maps and Zarr stores."""

from __future__ import annotations

import json
import tracemalloc

import numpy as np
import pytest

from filterpy_noisecov import LinearModel, estimate_cm, simulate, steady_state_gain
from filterpy_noisecov._stream_files import open_streamed_log, streamed_cm
from filterpy_noisecov.cli import main
from filterpy_noisecov.exceptions import DimensionError, FileFormatError, ModelError

F = [[0.9, 0.1], [0.0, 0.8]]
MODEL = LinearModel(F, np.eye(2))
Q, R = np.diag([0.5, 0.3]), np.diag([1.0, 0.4])


@pytest.fixture
def files(tmp_path):
    z = np.asarray(simulate(MODEL, Q, R, 30_000, rng=3))
    np.save(tmp_path / "z.npy", z)
    (tmp_path / "m.json").write_text(json.dumps({"F": F, "H": np.eye(2).tolist()}))
    return tmp_path, z


def _cli_json(capsys, *argv):
    assert main([*argv, "--json", "-"]) == 0
    return json.loads(capsys.readouterr().out)


def test_streamed_npy_equals_in_memory_cm(files, capsys):
    path, z = files
    want = estimate_cm(MODEL, z, Q0=np.eye(2), R0=np.eye(2))
    got = _cli_json(
        capsys, "estimate", str(path / "m.json"), str(path / "z.npy"), "--stream",
        "--chunk-rows", "4099",
    )  # fmt: skip
    np.testing.assert_allclose(got["Q"], want.Q, rtol=1e-10, atol=1e-14)
    np.testing.assert_allclose(got["R"], want.R, rtol=1e-10, atol=1e-14)
    assert got["data"] == {"n_samples": 30_000, "streamed": True}
    L = steady_state_gain(MODEL, np.eye(2), np.eye(2)).filter_gain
    gain_file = path / "gain.json"
    gain_file.write_text(json.dumps({"F": F, "H": np.eye(2).tolist(), "filter_gain": L.tolist()}))
    in_memory = _cli_json(capsys, "estimate", str(gain_file), str(path / "z.npy"))
    streamed = _cli_json(capsys, "estimate", str(gain_file), str(path / "z.npy"), "--stream")
    np.testing.assert_allclose(streamed["Q"], in_memory["Q"], rtol=1e-10, atol=1e-14)
    np.testing.assert_allclose(streamed["R"], in_memory["R"], rtol=1e-10, atol=1e-14)


def test_zarr_group_with_inputs_equals_in_memory_cm(tmp_path, capsys):
    zarr = pytest.importorskip("zarr")
    model = LinearModel([[0.95]], [[1.0]], B=[[0.5]])
    u = np.cos(np.arange(20_000) / 40.0)[:, None]
    z = np.asarray(simulate(model, 0.2, 1.0, 20_000, inputs=u, rng=4))
    group = zarr.open_group(str(tmp_path / "log.zarr"), mode="w")
    group.create_array("z", shape=z.shape, chunks=(3000, 1), dtype="f8")[:] = z
    group.create_array("u", shape=u.shape, chunks=(3000, 1), dtype="f8")[:] = u
    (tmp_path / "m.json").write_text(json.dumps({"F": [[0.95]], "H": [[1.0]], "B": [[0.5]]}))
    got = _cli_json(capsys, "estimate", str(tmp_path / "m.json"), str(tmp_path / "log.zarr"))
    want = estimate_cm(model, z, inputs=u, Q0=np.eye(1), R0=np.eye(1))
    np.testing.assert_allclose(got["Q"], want.Q, rtol=1e-10)
    np.testing.assert_allclose(got["R"], want.R, rtol=1e-10)


def test_streaming_holds_a_few_chunks_not_the_log(tmp_path):
    n = 2_000_000  # 32 MB on disk
    z = np.asarray(simulate(MODEL, Q, R, n, rng=5))
    np.save(tmp_path / "big.npy", z)
    del z
    log = open_streamed_log(tmp_path / "big.npy", MODEL)
    L = steady_state_gain(MODEL, np.eye(2), np.eye(2)).filter_gain
    tracemalloc.start()
    try:
        est = streamed_cm(MODEL, log, L, chunk_rows=2**15)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    chunk_bytes = 2**15 * 2 * 8
    assert peak < 12 * chunk_bytes + 2**21, peak  # a handful of chunk-sized arrays
    assert est.n_samples == n


def test_streaming_refuses_what_it_cannot_do(files, capsys):
    path, z = files
    model_file, data = str(path / "m.json"), str(path / "z.npy")
    assert main(["estimate", model_file, data, "--stream", "--method", "mle"]) == 2
    assert "--method mle needs the whole log" in capsys.readouterr().err
    assert main(["estimate", model_file, data, "--stream", "--max-iterations", "3"]) == 2
    assert "--max-iterations do(es) not apply to a streamed log" in capsys.readouterr().err
    np.savetxt(path / "z.csv", z[:10], delimiter=",")
    assert main(["estimate", model_file, str(path / "z.csv"), "--stream"]) == 2
    assert "--stream reads .npy files" in capsys.readouterr().err
    np.save(path / "wide.npy", np.zeros((10, 3)))
    with pytest.raises(DimensionError, match=r"shape \(10, 3\).*\(n_samples, 2\)"):
        open_streamed_log(path / "wide.npy", MODEL)
    np.save(path / "fortran.npy", np.asfortranarray(z[:100]))
    with pytest.raises(FileFormatError, match="Fortran"):
        open_streamed_log(path / "fortran.npy", MODEL)
    with pytest.raises(ModelError, match="Zarr group with arrays 'z'"):
        open_streamed_log(path / "z.npy", LinearModel(F, np.eye(2), B=np.ones((2, 1))))
    bad = z.copy()
    bad[20_001, 1] = np.inf
    np.save(path / "bad.npy", bad)
    assert (
        main(["estimate", model_file, str(path / "bad.npy"), "--stream", "--chunk-rows", "8192"])
        == 2
    )
    assert "rows 16384..24575" in capsys.readouterr().err
