"""Scale: studies of 10^3, 10^4 and 10^5 cases on 1, 2 and 4 devices and on 2 processes.

Each configuration runs in fresh processes (the device count is fixed when JAX
starts). A process first solves a warm-up study (the 10^3 grid; its time, compilation
included, is reported apart), then the measured study with `run_study` (checkpointed
chunks of 4096 cases, the path a long study takes), and reports its wall time, the
part of it spent tracing and compiling programs the warm-up did not meet, solves per
second with and without that part, the successful cases and its peak resident memory. The grid: stick contact on water, E from 10 kPa to
10 MPa (geometric), depth 0.5-10 mm, h0 0.3-3 mm (geometric), a = 5.5 mm, Re = 50 mm.

Configurations:

- `1 device`: one CPU device (the default here).
- `2 devices`, `4 devices`: host devices forced with
  `XLA_FLAGS=--xla_force_host_platform_device_count=K` and `devices=K` (on a CPU the
  default is one device); each chunk is split over them.
  On a CPU they take turns (XLA:CPU deadlocks running two host devices at once), so
  this measures the cost of the split, not a speed-up.
- `2 processes`: two shards (`--shard 1/2`, `2/2`) run at once, one device each: how
  a CPU's cores are used in parallel; the rate is all cases over the slower shard's
  time.

On an accelerator (`--gpu`): 1 device only, with the 10^5 grid and a chunk of 65536;
the target there is 10^5 solves per second on one GPU.

Writes `benchmarks/results/scale.md` (`--out`). Run time on 2 cores: ~25 min (the 10^5
grid only on 1 device and on 2 processes; `--sizes` to choose).

Usage: python benchmarks/scale.py [--sizes 1000 10000 100000] [--out FILE] [--gpu]
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import subprocess
import sys
import tempfile
import time

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
SHAPES = {1000: (10, 10, 10), 10000: (25, 20, 20), 100000: (50, 50, 40)}


def grid(n: int, chunk: int = 4096) -> dict:
    nE, nd, nh = SHAPES[n]
    return dict(E={"geomspace": [1e4, 1e7, nE]}, depth={"linspace": [0.5e-3, 10e-3, nd]},
                h0={"geomspace": [0.3e-3, 3e-3, nh]}, chunk_size=chunk)


CHILD = """
import json, os, resource, sys, time
import membrane_jax as mj, jax, jax.monitoring
import numpy as np
spec = json.loads(sys.argv[1])
compiling = [0.0]
EVENTS = ("/jax/core/compile/jaxpr_trace_duration", "/jax/core/compile/jaxpr_to_mlir_module_duration",
          "/jax/core/compile/backend_compile_duration")
def on_duration(event, duration, **kw):
    if event in EVENTS:
        compiling[0] += duration
jax.monitoring.register_event_duration_secs_listener(on_duration)
t = time.perf_counter()
mj.run_study(spec["warm"], os.path.join(spec["tmp"], "warm"), progress=False, shard=spec["shard"],
             devices=spec["devices"])
warm = time.perf_counter() - t
compiling[0] = 0.0
t = time.perf_counter()
r = mj.run_study(spec["grid"], os.path.join(spec["tmp"], "study"), progress=False, shard=spec["shard"],
                 merge=False, devices=spec["devices"])
run = time.perf_counter() - t
print(json.dumps(dict(warm=warm, run=run, compile=compiling[0], cases=r.cases, failed=r.failed,
                      devices=len(jax.local_devices()),
                      platform=jax.devices()[0].platform,
                      rss=resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0)))
"""


def _child(spec: dict, devices: int, timeout: float) -> subprocess.Popen:
    env = dict(os.environ)
    env["PYTHONPATH"] = ROOT + os.pathsep + env.get("PYTHONPATH", "")
    if devices > 1:
        env["XLA_FLAGS"] = (env.get("XLA_FLAGS", "") + f" --xla_force_host_platform_device_count={devices}").strip()
    return subprocess.Popen([sys.executable, "-c", CHILD, json.dumps(spec)], env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)


def _result(proc: subprocess.Popen, timeout: float) -> dict:
    out, err = proc.communicate(timeout=timeout)
    if proc.returncode != 0:
        raise RuntimeError(f"child failed ({proc.returncode}):\n{err[-3000:]}")
    return json.loads(out.strip().splitlines()[-1])


def run_config(n: int, name: str, timeout: float, chunk: int) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        if name == "2 processes":
            procs = [_child(dict(warm=grid(1000, chunk), grid=grid(n, chunk), shard=f"{k}/2",
                                 tmp=os.path.join(tmp, str(k)), devices=1), 1, timeout) for k in (1, 2)]
            parts = [_result(p, timeout) for p in procs]
            run = max(p["run"] for p in parts)
            slow = max(parts, key=lambda p: p["run"])
            return dict(warm=max(p["warm"] for p in parts), run=run, compile=slow["compile"],
                        cases=sum(p["cases"] for p in parts),
                        failed=sum(p["failed"] for p in parts), rss=sum(p["rss"] for p in parts),
                        devices=1, platform=parts[0]["platform"])
        devices = int(name.split()[0])
        return _result(_child(dict(warm=grid(1000, chunk), grid=grid(n, chunk), shard="1/1", tmp=tmp,
                                   devices=devices), devices,
                              timeout), timeout)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sizes", type=int, nargs="+", default=[1000, 10000, 100000], choices=sorted(SHAPES))
    ap.add_argument("--out", default=os.path.join(HERE, "results", "scale.md"))
    ap.add_argument("--gpu", action="store_true", help="one accelerator device, chunks of 65536")
    ap.add_argument("--timeout", type=float, default=3600.0)
    args = ap.parse_args()
    configs = ["1 device"] if args.gpu else ["1 device", "2 devices", "4 devices", "2 processes"]
    chunk = 65536 if args.gpu else 4096
    lines = [
        "# Scale: studies on several devices and processes",
        "",
        f"Measured {datetime.date.today()} on {platform.node() or 'this machine'} ({os.cpu_count()} cores), "
        f"`python benchmarks/scale.py{' --gpu' if args.gpu else ''}`. Grid: stick, water, E 10 kPa-10 MPa, "
        "depth 0.5-10 mm, h0 0.3-3 mm (see the script). Warm-up: the 10^3 grid first in each process, "
        "compilation included; run: the measured study after it (`run_study`, checkpointed chunks), "
        "which still traces and compiles the programs the warm-up did not meet (their time is the "
        "'compiling' column: tracing, lowering and XLA compilation summed, of the slower process "
        "for 2 processes). Memory: peak resident set (sum over processes).",
        "",
        "| cases | configuration | devices | warm-up (s) | run (s) | of which compiling (s) | solves/s "
        "| solves/s without compiling | successful | peak memory (MiB) |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]

    def write():
        os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
        with open(args.out, "w") as fh:
            fh.write("\n".join(lines) + "\n")

    for n in args.sizes:
        for name in configs:
            if n == 100000 and name in ("2 devices", "4 devices") and not args.gpu:
                continue  # they take turns on a CPU: the 10^4 rows show their cost
            t = time.perf_counter()
            r = run_config(n, name, args.timeout, chunk)
            rate = r["cases"] / r["run"]
            net = r["cases"] / max(r["run"] - r["compile"], 1e-9)
            lines.append(f"| {n} | {name} | {r['devices']} ({r['platform']}) | {r['warm']:.1f} | {r['run']:.1f} | "
                         f"{r['compile']:.1f} | {rate:.0f} | {net:.0f} | {r['cases'] - r['failed']}/{r['cases']} | "
                         f"{r['rss']:.0f} |")
            print(lines[-1], f"[{time.perf_counter() - t:.0f} s]", flush=True)
            write()
    write()


if __name__ == "__main__":
    np.seterr(all="ignore")
    main()
