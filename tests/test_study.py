"""Studies: grids from TOML, shards and their merge, checkpoints that survive SIGKILL,
several devices, and `jax.distributed` with two processes as two hosts."""

import json
import os
import signal
import socket
import subprocess
import sys
import textwrap
import time

import membrane_jax as mj
import numpy as np
import pytest

from helpers import subprocess_env

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

# A small grid: 12 cases of two laws on a fixed mesh (one program), stiff to soft.
GRID = textwrap.dedent(
    """\
    # a small study
    E = {geomspace = [3e4, 1e6, 3]}
    depth = [2e-3, 4e-3]
    contact = ["stick", "slip"]
    n_segments = 32
    rtol = 1e-8
    chunk_size = 2
    """
)
FLOATS = ("force", "pressure", "R0", "edge_angle", "edge_tension", "min_hoop_tension")


_env = subprocess_env


def _cli(*args, cwd, env=None, **kw):
    return subprocess.Popen([sys.executable, "-m", "membrane_jax._cli", *args], cwd=cwd, env=env or _env(),
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, **kw)


@pytest.fixture(scope="module")
def grid_file(tmp_path_factory):
    path = tmp_path_factory.mktemp("grid") / "grid.toml"
    path.write_text(GRID)
    return path


@pytest.fixture(scope="module")
def whole(grid_file, tmp_path_factory):
    """The study solved in one uninterrupted run (in this process)."""
    out = tmp_path_factory.mktemp("whole") / "study"
    report = mj.run_study(grid_file, out, progress=False)
    return report, mj.read_study(out, mmap=False)


def manifest_units(out):
    with open(os.path.join(out, "study.json")) as f:
        return json.load(f)["units"]


def _same(a, b, rtol=0.0):
    assert np.array_equal(a["case"], b["case"])
    assert np.array_equal(a["result"], b["result"])
    for name in FLOATS:
        np.testing.assert_allclose(a[name], b[name], rtol=rtol, atol=0.0, equal_nan=True, err_msg=name)


def test_the_grid_reads_from_toml_and_bad_entries_are_named(grid_file, tmp_path):
    grid = mj.load_grid(grid_file)
    assert grid["parameters"]["E"] == pytest.approx([3e4, np.sqrt(3e4 * 1e6), 1e6])
    assert grid["parameters"]["depth"] == [2e-3, 4e-3]
    assert grid["parameters"]["h0"] == 1e-3  # the default, held fixed
    assert grid["contact"] == ["stick", "slip"] and grid["options"]["chunk_size"] == 2
    assert mj.load_grid(grid) == grid  # canonical form is a fixed point
    for text, word in [("Ee = 1.0", "Ee"), ("E = -1.0", "E"), ("depth = {linspace = [1, 2]}", "depth"),
                       ("contact = 'glue'", "contact"), ("chunk_size = 0", "chunk_size"), ("E = [", "TOML")]:
        bad = tmp_path / "bad.toml"
        bad.write_text(text)
        with pytest.raises(ValueError, match=word):
            mj.load_grid(bad)


def test_a_study_is_the_sweep_of_its_grid(whole):
    report, table = whole
    assert (report.cases, report.resumed, report.solved) == (12, 0, 12)
    assert report.merged is not None and os.path.isdir(report.merged)
    ref = mj.sweep(E=np.geomspace(3e4, 1e6, 3), depth=[2e-3, 4e-3], contact=["stick", "slip"], n_segments=32,
                   rtol=1e-8, progress=False)
    assert np.array_equal(table["case"], np.arange(12))
    assert list(table["contact"]) == list(ref.parameters["contact"].reshape(-1))
    np.testing.assert_array_equal(table["E"], ref.parameters["E"].reshape(-1))
    np.testing.assert_array_equal(table["result"], ref.result.reshape(-1))
    assert table["success"].sum() >= 8
    for name in FLOATS:
        np.testing.assert_allclose(table[name], getattr(ref, name).reshape(-1), rtol=1e-13, equal_nan=True)
    # Taut law: `wrinkled` flags a compressive hoop tension, and no zone is located, so
    # every zone column is empty (NaN), in metres.
    np.testing.assert_array_equal(table["n_wrinkled_zones"], ref.n_wrinkled_zones.reshape(-1))
    ok = table["success"]
    assert table["wrinkled"][ok].any()
    np.testing.assert_array_equal(table["wrinkled"][ok], table["min_hoop_tension"][ok] < 0.0)
    for name in [f"zone{i}_{end}" for i in range(1, 5) for end in ("start", "end")]:
        assert np.all(np.isnan(table[name])), name
    assert manifest_units(report.out)["zone1_start"] == "m"
    # The columns memory-map and go into a data frame as they are (1-D each).
    mapped = mj.read_study(report.out, columns=["force", "result"])
    assert isinstance(mapped["force"], np.memmap) and mapped["force"].shape == (12,)
    with open(os.path.join(report.out, "study.json")) as f:
        manifest = json.load(f)
    assert manifest["units"]["force"] == "N" and manifest["shape"] == [2, 3, 2]


def test_shards_merge_only_when_every_case_is_there_once(grid_file, whole, tmp_path):
    out = tmp_path / "sharded"
    for k in (1, 2):
        r = mj.run_study(grid_file, out, shard=f"{k}/3", progress=False)
        assert r.merged is None and r.cases == 4
    with pytest.raises(mj.StudyError, match="not solved yet"):
        mj.merge_study(out)
    with pytest.raises(mj.StudyError, match="split into"):
        mj.run_study(grid_file, out, shard="1/2", progress=False)
    other = dict(mj.load_grid(grid_file))
    other["options"] = dict(other["options"], rtol=1e-9)
    with pytest.raises(mj.StudyError, match="another grid"):
        mj.run_study(other, out, shard="3/3", progress=False)
    mj.run_study(grid_file, out, shard="3/3", progress=False)
    from membrane_jax._cli import main

    assert main(["merge", str(out), "--csv", str(tmp_path / "t.csv")]) == 0
    _same(mj.read_study(out), whole[1], rtol=1e-13)
    rows = (tmp_path / "t.csv").read_text().splitlines()
    assert rows[0].startswith("case,contact,E,") and len(rows) == 13
    assert rows[1].split(",")[:2] == ["0", "stick"]
    # A case present twice (a chunk copied into another part) is refused.
    part = out / "part-1-of-3"
    (out / "part-2-of-3" / "chunk-000099.npz").write_bytes((part / "chunk-000000.npz").read_bytes())
    with pytest.raises(mj.StudyError, match="more than once"):
        mj.merge_study(out)


KILL_GRID = "E = {geomspace = [3e4, 1e6, 20]}\ndepth = [2e-3, 4e-3]\nn_segments = 32\nrtol = 1e-8\nchunk_size = 2\n"


def test_a_killed_study_resumes_without_solving_a_case_twice(tmp_path):
    grid_file = tmp_path / "kill.toml"
    grid_file.write_text(KILL_GRID)
    out = tmp_path / "killed"
    proc = _cli("sweep", str(grid_file), "--out", str(out), cwd=tmp_path)
    part = out / "part-1-of-1"
    deadline = time.monotonic() + 600
    while time.monotonic() < deadline:
        if part.is_dir() and len(list(part.glob("chunk-*.npz"))) >= 2:
            break
        if proc.poll() is not None:
            pytest.fail(f"the study ended before it was killed: {proc.communicate()}")
        time.sleep(0.01)
    proc.send_signal(signal.SIGKILL)
    proc.communicate()
    chunks = sorted(part.glob("chunk-*.npz"))
    assert 2 <= len(chunks) < 20, "killed mid-run"
    before = sum(np.load(c)["case"].size for c in chunks)  # every file left is whole
    assert not (out / "columns").exists()
    done = subprocess.run([sys.executable, "-m", "membrane_jax._cli", "sweep", str(grid_file), "--out", str(out)],
                          cwd=tmp_path, env=_env(), capture_output=True, text=True, timeout=900)
    assert done.returncode == 0, done.stderr
    assert f"({before} already solved, {40 - before} solved now)" in done.stdout
    assert f"{before} of 40 cases already solved" in done.stderr
    assert "40/40 cases" in done.stderr and "cases/s" in done.stderr  # progress: done, rate
    assert not list(part.glob(".*.tmp"))
    mj.run_study(grid_file, tmp_path / "uninterrupted", progress=False)
    _same(mj.read_study(out), mj.read_study(tmp_path / "uninterrupted"))  # bit for bit


FORCED = textwrap.dedent(
    """\
    import json, sys
    import numpy as np
    import jax
    import membrane_jax as mj
    kw = dict(E=np.geomspace(3e4, 1e6, 5), depth=[2e-3, 4e-3], n_segments=32, rtol=1e-8, progress=False)
    many = mj.sweep(**kw, devices=4)
    one = mj.sweep(**kw, devices=1)
    print(json.dumps(dict(devices=len(jax.local_devices()), many=many.force.tolist(), one=one.force.tolist(),
                          rm=many.result.tolist(), r1=one.result.tolist())))
    """
)


def test_a_sweep_over_four_devices_is_the_sweep_on_one(tmp_path):
    script = tmp_path / "forced.py"
    script.write_text(FORCED)
    done = subprocess.run([sys.executable, str(script)], cwd=tmp_path, capture_output=True, text=True, timeout=900,
                          env=_env(XLA_FLAGS="--xla_force_host_platform_device_count=4"))
    assert done.returncode == 0, done.stderr
    res = json.loads(done.stdout.strip().splitlines()[-1])
    assert res["devices"] == 4
    assert res["rm"] == res["r1"] and np.sum(np.asarray(res["rm"]) == 0) >= 6
    np.testing.assert_allclose(res["many"], res["one"], rtol=1e-14, equal_nan=True)


def _free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_a_distributed_study_on_two_processes_as_two_hosts(grid_file, whole, tmp_path):
    out = tmp_path / "dist"
    port = _free_port()
    procs = [
        _cli("sweep", str(grid_file), "--out", str(out), "--distributed", "--coordinator", f"127.0.0.1:{port}",
             "--num-processes", "2", "--process-id", str(i), "--no-progress", cwd=tmp_path)
        for i in range(2)
    ]
    outs = [p.communicate(timeout=900) for p in procs]
    assert [p.returncode for p in procs] == [0, 0], outs
    assert "study 1/2: 6 cases" in outs[0][0] and "study 2/2: 6 cases" in outs[1][0]
    assert "merged" in outs[0][0] and "merged" not in outs[1][0]  # process 0 merges
    _same(mj.read_study(out), whole[1], rtol=1e-13)


def test_merge_and_sweep_commands_report_bad_input(grid_file, tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("E = -3.0\n")
    from membrane_jax._cli import main

    assert main(["sweep", str(bad), "--out", str(tmp_path / "x")]) == 2
    assert not (tmp_path / "x").exists()  # nothing half-made
    assert main(["merge", str(tmp_path / "nothing")]) == 2
    assert main(["sweep", str(grid_file), "--shard", "3/2"]) == 2
