"""Shared case tables and helpers for the solver tests (no JAX import here).

Compile cost drives the layout: every distinct (contact, n_segments, solver, rtol,
profiles, batch shape) compiles a new XLA program (tens of seconds on the 2-core
machine). So the default run solves each contact law's cases in ONE batch of a fixed
width `BATCH` (padded by repeating the last case), with the solver's own choice of mesh
(`n_segments=None`, refined where needed), and reuses those programs across tests.

The reference values (SciPy `solve_bvp`, ~0.5-3 s per case) are computed in a spawned
worker process while the main process compiles the JAX programs.
"""

from __future__ import annotations

import concurrent.futures
import itertools
import multiprocessing
import os
import sys

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

# Parameter order of a case tuple.
KEYS = ("E", "h0", "depth", "a", "Re", "rho", "g")
CONTACTS = ("stick", "slip", "rounded")

A, RE, H0, RHO, G = 5.5e-3, 0.05, 1e-3, 1000.0, 9.81
# Non-default geometry and thickness.
A2, RE2, H02 = 3e-3, 0.03, 0.5e-3

REL_TOL_REFERENCE = 1e-8
BATCH = 16  # fixed lane count of every batched default-run solve (one program per law)
SEGMENTS = None  # the solver chooses and refines the mesh, as for a user

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
# The suite's compilation cache (tests/conftest.py): "" switches it off.
TEST_CACHE = os.environ.get(
    "MEMBRANE_JAX_TEST_CACHE", os.path.join(ROOT, ".pytest_cache", "jax_compilation_cache")
)


def subprocess_env(**extra) -> dict[str, str]:
    """The environment of a test's child process (the README's commands, an example, a
    study's workers): the package importable from the checkout, and the suite's
    compilation cache as the package's cache, so that a child loads the programs the
    test workers compiled (and they its own) instead of compiling them again."""
    env = dict(os.environ)
    env["PYTHONPATH"] = ROOT + os.pathsep + env.get("PYTHONPATH", "")
    env["MEMBRANE_JAX_CACHE_DIR"] = TEST_CACHE or "off"
    env.update(extra)
    return env


def case(E, depth, h0=H0, a=A, Re=RE, rho=RHO, g=G):
    return dict(E=float(E), h0=float(h0), depth=float(depth), a=float(a), Re=float(Re),
                rho=float(rho), g=float(g))


def label(c):
    grav = "g" if c["rho"] * c["g"] > 0 else "nog"
    geo = ""
    if (c["a"], c["Re"], c["h0"]) != (A, RE, H0):
        geo = f"-a{c['a']:g}-Re{c['Re']:g}-h{c['h0']:g}"
    return f"E{c['E']:g}-d{c['depth'] * 1e3:g}mm-{grav}{geo}"


# Representative subset cross-checked in the default run (all pick 16 segments):
# E 1e4..1e8, depth 1 um and 0.2..15 mm, gravity on/off, non-default a, Re, h0.
DEFAULT_CASES = [
    case(1e6, 6e-3),  # the paper's case
    case(1e6, 0.2e-3),
    case(1e8, 15e-3),
    case(1e5, 2e-3),
    case(1e4, 6e-3),
    case(1e6, 2e-3, rho=0.0),
    case(1e4, 0.2e-3, rho=0.0),
    case(1e8, 0.2e-3, rho=0.0),
    case(1e6, 2e-3, h0=H02, a=A2, Re=RE2),
    case(1e5, 6e-3, h0=H02, a=A2, Re=RE2),
    # 1 um deep: strains ~1e-10, where tensions formed from `lam = 1 + e` keep ~6 digits
    # and the Newton iteration does not converge; the solver must use the strains.
    case(1e6, 1e-6, rho=0.0),
]

# Scaling partners (not cross-checked; compared with a DEFAULT_CASES entry):
# rho g = 0: F(E, h0) / F(E', h0') = E h0 / (E' h0'), and with gravity
# F(E, h0) = F(2E, h0/2) (same C and G).
SCALING_NOGRAVITY = (5, case(3e6, 2e-3, h0=0.2e-3, rho=0.0))  # partner of DEFAULT_CASES[5]
SCALING_GRAVITY = (0, case(2e6, 6e-3, h0=0.5e-3))  # partner of DEFAULT_CASES[0]

# A soft, deep case in which the membrane folds over the punch (outside the model).
FOLD_CASE = case(300.0, 10e-3)

# Lane layout of the default batch of every contact law.
BATCH_CASES = DEFAULT_CASES + [SCALING_NOGRAVITY[1], SCALING_GRAVITY[1], FOLD_CASE]
I_SCALE_NOG = len(DEFAULT_CASES)
I_SCALE_G = len(DEFAULT_CASES) + 1
I_FOLD = len(DEFAULT_CASES) + 2
assert len(BATCH_CASES) <= BATCH

# The full grid (slow): E x depth x {gravity, no gravity, non-default a/Re/h0}.
GRID_E = (1e4, 1e5, 1e6, 1e8)
GRID_DEPTH = (0.2e-3, 2e-3, 6e-3, 15e-3)
GRID_VARIANTS = (
    dict(),
    dict(rho=0.0),
    dict(h0=H02, a=A2, Re=RE2),
    dict(h0=H02, a=A2, Re=RE2, rho=0.0),
)
FULL_GRID = [case(E, d, **v) for v, E, d in itertools.product(GRID_VARIANTS, GRID_E, GRID_DEPTH)]


def arrays(cases, width=None):
    """Case dicts -> dict of 1-D float arrays, padded to `width` lanes by repeating the last."""
    cases = list(cases)
    if width is not None:
        if len(cases) > width:
            raise ValueError(f"{len(cases)} cases do not fit a batch of {width}")
        cases = cases + [cases[-1]] * (width - len(cases))
    return {k: np.array([c[k] for c in cases], dtype=float) for k in KEYS}


def rel(x, y):
    """Relative difference |x - y| / |y| (elementwise)."""
    x, y = np.asarray(x, dtype=float), np.asarray(y, dtype=float)
    return np.abs(x - y) / np.abs(y)


# --------------------------------------------------------------------------- reference
def reference_case(contact, c, tol=1e-10):
    """SciPy reference for one case, reduced to picklable scalars."""
    from reference_scipy import reference_solve

    out = reference_solve(c["E"], c["h0"], c["depth"], contact, c["a"], c["Re"], c["rho"],
                          c["g"], tol=tol)
    keys = ("force", "force_membrane", "force_pressure", "pressure", "R0", "lam_s0",
            "lam_phi0", "alpha0", "success", "folded", "tol_met")
    return {k: out[k] for k in keys}


class ReferencePool:
    """Computes reference values in one spawned worker (overlapping JAX compilation).

    Falls back to computing in-process if a worker cannot be started.
    """

    def __init__(self, jobs):
        self._jobs = list(jobs)
        self._futures = {}
        self._pool = None
        try:
            ctx = multiprocessing.get_context("spawn")
            self._pool = concurrent.futures.ProcessPoolExecutor(max_workers=1, mp_context=ctx)
            for contact, c in self._jobs:
                self._futures[(contact, label(c))] = self._pool.submit(reference_case, contact, c)
        except Exception:  # pragma: no cover - environment dependent
            self._futures = {}
            self._pool = None

    def get(self, contact, c):
        key = (contact, label(c))
        fut = self._futures.get(key)
        if fut is not None:
            try:
                return fut.result()
            except Exception:  # pragma: no cover - a broken worker: recompute here
                pass
        return reference_case(contact, c)

    def close(self):
        if self._pool is not None:
            self._pool.shutdown(wait=False, cancel_futures=True)


# --------------------------------------------------------------------------- JAX solves
SOLVE_FIELDS = ("force", "force_membrane", "force_pressure", "pressure", "R0", "edge_angle",
                "edge_tension", "lam_s0", "lam_phi0", "min_hoop_tension",
                "first_integral_error", "result", "success")

# Which default-run batch carries profiles (one program per law; see the module doc).
BATCH_PROFILES = {"stick": True, "slip": True, "rounded": False}
_BATCH_CACHE: dict = {}


def batch_solve(contact, cases, profiles=None):
    """One batched `solve` of up to `BATCH` cases (padded), sliced back to `len(cases)`.

    Uses the default-run programs of `contact` (fixed width), so every call with the
    same contact reuses the compiled programs within the process.
    """
    import jax
    import membrane_jax

    profiles = BATCH_PROFILES[contact] if profiles is None else profiles
    n = len(cases)
    x = arrays(cases, BATCH)
    sol = membrane_jax.solve(x["E"], x["h0"], x["depth"], contact, x["a"], x["Re"], x["rho"],
                             x["g"], profiles=profiles, throw=False, n_segments=SEGMENTS)
    return jax.tree_util.tree_map(lambda v: np.asarray(v)[:n], sol)


def default_batch(contact):
    """The default-run batch of `contact` (BATCH_CASES), solved once per process."""
    if contact not in _BATCH_CACHE:
        _BATCH_CACHE[contact] = batch_solve(contact, BATCH_CASES)
    return _BATCH_CACHE[contact]


def single_solve(contact, c, **kw):
    """One scalar `solve` (shape ())."""
    import membrane_jax

    kw.setdefault("n_segments", SEGMENTS)
    kw.setdefault("throw", False)
    return membrane_jax.solve(c["E"], c["h0"], c["depth"], contact, c["a"], c["Re"], c["rho"],
                              c["g"], **kw)
