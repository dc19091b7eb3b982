"""The `membrane-jax sweep` and `membrane-jax merge` subcommands: studies (`_study`).

`sweep GRID.toml --out DIR [--shard K/N]` solves one shard of a study into a study
directory, checkpointing every chunk; run again, it finishes what is missing. With
`--distributed`, each process of a `jax.distributed` job (several hosts, or several
processes of one) solves the shard of its process index, waits for the others, and
process 0 merges. `merge DIR` joins the shards' parts after checking every case is
there once.
"""

from __future__ import annotations

import argparse
import os
import sys
from typing import Any

from ._cli import InputError

# The barrier at the end of a distributed study waits this long for the slowest process.
BARRIER_TIMEOUT_S = 7 * 24 * 3600


def add_study_commands(subparsers: Any) -> None:
    """Add the `sweep` and `merge` subcommands (listed in `_cli._EXTRA_COMMANDS`)."""
    p = subparsers.add_parser(
        "sweep",
        help="solve a grid of cases (a study) into a directory: sharded, checkpointed, resumable",
        description=(
            "Solve the grid of GRID (a TOML file: each parameter a number, a list or "
            "{linspace = [lo, hi, n]} / {geomspace = [lo, hi, n]}, SI units; contact, "
            "rtol, wrinkling, n_segments, chunk_size) into the study directory --out. "
            "Every chunk of cases is written as it is solved (atomically), so the same "
            "command run again after an interruption solves only what is missing. "
            "--shard K/N solves the K-th of N interleaved shares (one per job of an "
            "array job; then `membrane-jax merge DIR`). When the study is complete it is "
            "merged into DIR/columns/<name>.npy (read back with "
            "membrane_jax.read_study(DIR)). Failed cases are results (their code in the "
            "`result` column), not errors. Exit code: 0 the shard was solved, 2 bad "
            "input (a bad grid, or a directory of another study or split)."
        ),
        allow_abbrev=False,
    )
    p.add_argument("grid", metavar="GRID.toml", help="the grid (TOML)")
    p.add_argument("--out", metavar="DIR", default=None,
                   help="the study directory (default: GRID's name without .toml, plus '-study')")
    p.add_argument("--shard", metavar="K/N", default="1/1", help="solve shard K of N (default 1/1: all)")
    p.add_argument("--devices", metavar="K", type=int, default=None,
                   help="spread each chunk over the first K local devices (default: every accelerator; one CPU device)")
    p.add_argument("--csv", metavar="FILE", default=None, help="also write the merged table as CSV")
    p.add_argument("--progress", dest="progress", action="store_true", default=True,
                   help="a progress line per chunk on stderr: cases done, failed, rate, time left (default)")
    p.add_argument("--no-progress", dest="progress", action="store_false", help="no progress lines")
    p.add_argument("--distributed", action="store_true",
                   help="one process of a jax.distributed job: the shard is this process's index "
                   "(coordinator from --coordinator or JAX_COORDINATOR_ADDRESS; detected under Slurm)")
    p.add_argument("--coordinator", metavar="HOST:PORT", default=None, help="with --distributed: process 0's address")
    p.add_argument("--num-processes", metavar="N", type=int, default=None,
                   help="with --distributed: the number of processes (or MEMBRANE_JAX_NUM_PROCESSES)")
    p.add_argument("--process-id", metavar="I", type=int, default=None,
                   help="with --distributed: this process's index, 0..N-1 (or MEMBRANE_JAX_PROCESS_ID)")
    p.set_defaults(handler=run_sweep)

    m = subparsers.add_parser(
        "merge",
        help="join a study's shards into one table (checks every case is there once)",
        description=(
            "Join the parts of the study in DIR into DIR/columns/<name>.npy, after checking "
            "that every case of its grid was solved exactly once. Exit code: 0 merged, 2 a "
            "case missing or present twice, or no study in DIR."
        ),
        allow_abbrev=False,
    )
    m.add_argument("dir", metavar="DIR", help="the study directory")
    m.add_argument("--csv", metavar="FILE", default=None, help="also write the table as CSV")
    m.set_defaults(handler=run_merge)


def _env_int(value: int | None, name: str) -> int | None:
    if value is not None:
        return value
    text = os.environ.get(name)
    if text is None:
        return None
    try:
        return int(text)
    except ValueError:
        raise InputError(f"{name}={text!r}: not an integer") from None


def _write_csv(out: str, path: str) -> None:
    from . import _study
    from ._cli import write_text_atomic

    write_text_atomic(path, _study.csv_text(_study.read_study(out, mmap=False)))
    print(f"wrote {path}")


def run_sweep(args: argparse.Namespace) -> int:
    """Handler of `membrane-jax sweep`."""
    from . import _study

    out = args.out
    if out is None:
        stem = os.path.basename(args.grid)
        out = (stem[:-5] if stem.endswith(".toml") else stem) + "-study"
    try:
        grid = _study.load_grid(args.grid)
        shard = _study.parse_shard(args.shard)
    except ValueError as e:
        raise InputError(str(e)) from None
    distributed = None
    if args.distributed:
        import jax

        jax.distributed.initialize(
            coordinator_address=args.coordinator,
            num_processes=_env_int(args.num_processes, "MEMBRANE_JAX_NUM_PROCESSES"),
            process_id=_env_int(args.process_id, "MEMBRANE_JAX_PROCESS_ID"),
        )
        shard = (jax.process_index() + 1, jax.process_count())
        distributed = jax.process_index()
    try:
        report = _study.run_study(grid, out, shard=shard, devices=args.devices, progress=args.progress,
                                  merge=False)
    except (_study.StudyError, OSError) as e:
        raise InputError(str(e)) from None
    print(f"study {report.shard[0]}/{report.shard[1]}: {report.cases} cases ({report.resumed} already solved, "
          f"{report.solved} solved now), {report.failed} failed, {report.elapsed:.1f} s -> {report.out}")
    merge = shard[1] == 1
    if distributed is not None:
        from jax._src import distributed as jax_distributed

        jax_distributed.global_state.client.wait_at_barrier("membrane_jax_study_done", BARRIER_TIMEOUT_S * 1000)
        merge = distributed == 0
    if merge:
        try:
            path = _study.merge_study(out)
        except _study.StudyError as e:
            raise InputError(str(e)) from None
        print(f"merged {report.out}: {path}")
        if args.csv:
            _write_csv(out, args.csv)
    elif shard[1] > 1 and distributed is None:
        print(f"when every shard is done: membrane-jax merge {out}", file=sys.stderr)
    return 0


def run_merge(args: argparse.Namespace) -> int:
    """Handler of `membrane-jax merge`."""
    from . import _study

    try:
        path = _study.merge_study(args.dir)
    except (_study.StudyError, OSError) as e:
        raise InputError(str(e)) from None
    print(f"merged {args.dir}: {path}")
    if args.csv:
        _write_csv(args.dir, args.csv)
    return 0
