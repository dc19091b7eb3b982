"""`benchmarks/stability_map.py --workers N`: with solver subprocesses side by side, every
distinct problem is solved exactly once and its result lands on its own case.

The solver is stood in for by a fake `Worker` (no JAX solve): it answers each chunk with
a force computed from the chunk's own inputs, so a result written to the wrong case, a
chunk run twice or a chunk dropped is seen.
"""

from __future__ import annotations

import argparse
import collections
import os
import sys
import threading
import time

import numpy as np
import pytest

sys.path.insert(0, os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "benchmarks"))

import stability_map  # noqa: E402


def _args(workers: int) -> argparse.Namespace:
    return argparse.Namespace(
        batch=2, dedupe=True, dedupe_verify=1, seed=0, chunk_timeout=30.0,
        compile_allowance=240.0, budget=0.0, workers=workers, single_above=1 << 20,
        last_pass=True,
    )  # fmt: skip


def _payload(kw, pressure_offset=0.0) -> dict:
    """A fake solve's outputs, computed from the chunk's own inputs."""
    n = len(kw["E"])
    return dict(
        result=np.zeros(n, dtype=int), iterations=np.full(n, 7),
        first_integral_error=np.full(n, 1e-12), force=kw["E"] * kw["depth"],
        pressure=kw["h0"] + pressure_offset, edge_angle=np.full(n, 0.1),
    )  # fmt: skip


class _FakeWorker:
    """The parts of a stand-in `Worker` every test shares (no subprocess, no JAX)."""

    def __init__(self, in_process):
        self.compiled, self.restarts = set(), 0

    def ok(self, key, kw, pressure_offset=0.0):
        self.compiled.add(key)
        return "ok", _payload(kw, pressure_offset), 0.01

    def close(self):
        pass


@pytest.mark.parametrize("workers", [1, 2, 3])
def test_every_distinct_problem_is_solved_once_and_lands_on_its_case(monkeypatch, workers):
    calls = collections.Counter()  # (contact, E, h0, depth, a, rho) -> times solved
    used = set()
    lock = threading.Lock()

    class FakeWorker(_FakeWorker):
        def run(self, key, contact, kw, limit):
            time.sleep(0.002)  # lets the other threads take chunks meanwhile
            cases = set(zip(kw["E"], kw["h0"], kw["depth"], kw["a"], kw["rho"], strict=True))
            with lock:
                used.add(id(self))
                for case in cases:  # padding repeats a lane: count each case once per chunk
                    calls[(contact, *case)] += 1
            return self.ok(key, kw, float(contact == "slip"))

    monkeypatch.setattr(stability_map, "Worker", FakeWorker)
    g = stability_map.build_grid(2, 2, ("stick", "slip"))
    out, stats = stability_map.solve_all(g, _args(workers))
    n = len(g["E"])
    solved = np.nonzero(g["solved_as"] == np.arange(n))[0]
    assert stats["distinct"] == len(solved) < n  # some cases are copies
    expected = collections.Counter(
        (g["contact"][i], g["E"][i], g["h0"][i], g["depth"][i], g["a"][i], g["rho"][i])
        for i in solved
    )
    assert calls == expected  # each distinct problem exactly once, nothing else
    assert len(used) == workers  # every worker took work
    assert (out["result"] == 0).all()  # copies included
    np.testing.assert_array_equal(out["force"][solved], (g["E"] * g["depth"])[solved])
    np.testing.assert_array_equal(
        out["pressure"][solved], (g["h0"] + (g["contact"] == "slip"))[solved]
    )
    assert stats["workers"] == workers and stats["not_run"] == 0


@pytest.mark.parametrize("workers", [1, 2])
def test_a_stopped_chunk_is_tried_again_one_lane_per_chunk(monkeypatch, workers):
    """A chunk past its limit in lockstep is re-run one lane per chunk (each lane solved
    once more, alone), and above --single-above segments every chunk has one lane."""
    args = _args(workers)
    g = stability_map.build_grid(2, 2, ("stick", "slip"))
    seg = stability_map.expected_segments(g)
    assert seg is not None and len(set(seg.tolist())) > 1
    args.single_above = int(np.min(seg))  # every group above the smallest: one lane
    deepest = float(np.max(g["depth"]))
    solved = collections.Counter()  # case -> successful solves
    shapes = set()  # (N, chunk width)
    stopped = []
    lock = threading.Lock()

    class FakeWorker(_FakeWorker):
        def run(self, key, contact, kw, limit):
            time.sleep(0.002)
            cases = set(zip(kw["E"], kw["h0"], kw["depth"], kw["a"], kw["rho"], strict=True))
            n = len(kw["E"])
            with lock:
                shapes.add((key[1], n))
                if n > 1 and deepest in kw["depth"]:  # the deep lanes are slow in lockstep
                    stopped.append(cases)
                    return "timeout", None, limit
                for case in cases:
                    solved[(contact, *case)] += 1
            return self.ok(key, kw)

    monkeypatch.setattr(stability_map, "Worker", FakeWorker)
    out, stats = stability_map.solve_all(g, args)
    n = len(g["E"])
    idx = np.nonzero(g["solved_as"] == np.arange(n))[0]
    expected = collections.Counter(
        (g["contact"][i], g["E"][i], g["h0"][i], g["depth"][i], g["a"][i], g["rho"][i])
        for i in idx
    )
    assert stopped  # some lockstep chunks were stopped ...
    assert solved == expected  # ... and every problem was still solved once
    assert (out["result"] == 0).all() and stats["timed_out"] == 0
    assert stats["split"] == sum(len(c) for c in stopped)
    np.testing.assert_array_equal(out["force"][idx], (g["E"] * g["depth"])[idx])
    assert all(width == 1 for N, width in shapes if N > args.single_above)
    assert any(width > 1 for N, width in shapes if N <= args.single_above)


def test_a_single_lane_gets_the_full_compile_allowance(monkeypatch):
    """A chunk of several lanes that its worker has compiled before gets 1.5 times that
    first call as its allowance; a lane alone, whose time-out is final, gets the whole
    --compile-allowance: it may compile a program the first call did not need (solve's
    loading path: with a 44-s allowance a map lost 4 fold lanes so)."""
    args = _args(1)
    g = stability_map.build_grid(2, 2, ("stick", "slip"))
    shallow = float(np.min(g["depth"]))
    late = []  # (lanes, limit) of the calls that hold a shallow lane
    lock = threading.Lock()

    class FakeWorker(_FakeWorker):
        def run(self, key, contact, kw, limit):
            n = len(kw["E"])
            with lock:
                if shallow in kw["depth"]:
                    late.append((n, limit))
                    if limit < 100.0:  # it compiles a program of its own: 100 s
                        return "timeout", None, limit
            return self.ok(key, kw)

    monkeypatch.setattr(stability_map, "Worker", FakeWorker)
    out, stats = stability_map.solve_all(g, args)
    assert any(n > 1 and limit < 100.0 for n, limit in late)  # a chunk was stopped early ...
    assert all(limit >= args.chunk_timeout + args.compile_allowance for n, limit in late if n == 1)
    assert stats["timed_out"] == 0 and (out["result"] == 0).all()  # ... its lanes were not


@pytest.mark.parametrize("last_pass", [True, False])
def test_the_last_pass_solves_timed_out_and_died_lanes_again_alone(monkeypatch, last_pass):
    """A lane that timed out, or whose worker died, is solved once more at the end in a
    fresh worker with no other worker running, and that outcome is kept (a lane that timed
    out at 30.2 s beside another worker's compilation takes 2 s alone; a worker crowded by
    compiled programs can die in LLVM)."""
    args = _args(2)
    args.last_pass = last_pass
    g = stability_map.build_grid(2, 2, ("stick", "slip"))
    idx = np.unique(stability_map.representatives(g, True))

    def lane(i):
        return (g["contact"][i], g["E"][i], g["h0"][i], g["depth"][i], g["a"][i], g["rho"][i])

    slow, dies = lane(idx[0]), lane(idx[-1])
    assert slow != dies
    state = dict(alive=set(), made=0)  # live fake workers; workers made
    seen = []  # (lane, workers alive then, fresh worker)
    lock = threading.Lock()

    class FakeWorker(_FakeWorker):
        def __init__(self, in_process):
            super().__init__(in_process)
            with lock:
                state["made"] += 1
                state["alive"].add(id(self))
                self.calls = 0

        def run(self, key, contact, kw, limit):
            time.sleep(0.002)
            self.calls += 1
            lanes = {(contact, *c) for c in zip(kw["E"], kw["h0"], kw["depth"], kw["a"], kw["rho"], strict=True)}
            with lock:
                crowd = len(state["alive"])
            for lane, code in ((slow, "timeout"), (dies, "error")):
                if lane in lanes:
                    seen.append((lane, crowd, self.calls == 1))
                    if crowd > 1 or code == "error" and self.calls > 1:  # beside another / crowded
                        return (code, "died" if code == "error" else None, limit)
            return self.ok(key, kw)

        def close(self):
            with lock:
                state["alive"].discard(id(self))

    monkeypatch.setattr(stability_map, "Worker", FakeWorker)
    out, stats = stability_map.solve_all(g, args)
    first = {r: out["result"][i] for r, i in ((slow, idx[0]), (dies, idx[-1]))}
    if not last_pass:
        assert first[slow] == stability_map.TIMEOUT and first[dies] == stability_map.EXCEPTION
        assert stats["last_pass"] == [] and stats["timed_out"] == 1
        return
    assert (out["result"] == 0).all() and stats["timed_out"] == 0  # both solved in the end
    for r in (slow, dies):  # each one's last call: alone, the first in a new worker
        assert [(crowd, fresh) for lane, crowd, fresh in seen if lane == r][-1] == (1, True)
    rows = stats["last_pass"]
    assert all(after == 0 for _, _, after, _ in rows)
    befores = {lane(i): before for i, before, _, _ in rows}
    assert befores[slow] == stability_map.TIMEOUT and befores[dies] == stability_map.EXCEPTION
    assert set(befores.values()) == {stability_map.TIMEOUT, stability_map.EXCEPTION}
    assert len(rows) == len(befores)  # each failed lane solved again once
    np.testing.assert_array_equal(out["force"][idx], (g["E"] * g["depth"])[idx])
    lines = stability_map.last_pass_lines(g, stats["last_pass"], args)
    assert sum("| `successful` |" in line for line in lines) == len(rows)
    assert any("`timed_out` | `successful`" in line for line in lines)


def test_more_than_one_worker_needs_subprocesses():
    with pytest.raises(SystemExit):
        stability_map.main(["--workers", "2", "--chunk-timeout", "0", "--quick"])


def test_a_worker_drops_its_programs_when_crowded_after_each_chunk(monkeypatch):
    """The solver subprocess's loop checks the mapping count after every chunk, failed
    ones included (a worker can otherwise die at the mapping limit, e.g. at 2048 segments)."""
    calls = []

    class Conn:
        def __init__(self, msgs):
            self.msgs, self.sent = list(msgs), []

        def recv(self):
            return self.msgs.pop(0)

        def send(self, msg):
            self.sent.append(msg[0])
            calls.append("send")

    def fake_solve(contact, throw, **kw):
        if contact == "slip":
            raise RuntimeError("a failing chunk")
        n = len(kw["E"])
        return argparse.Namespace(**{k: np.zeros(n) for k in stability_map.FIELDS})

    monkeypatch.setattr(stability_map.mj, "solve", fake_solve)
    monkeypatch.setattr(stability_map, "release_if_crowded", lambda: calls.append("release"))
    kw = dict(E=np.ones(2))
    conn = Conn([("stick", kw), ("slip", kw), ("stick", kw), None])
    stability_map._worker_main(conn)
    assert conn.sent == ["ok", "error", "ok"]
    assert calls == ["send", "release"] * 3
