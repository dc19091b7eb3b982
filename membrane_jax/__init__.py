"""membrane_jax: indentation of a neo-Hookean membrane on an incompressible liquid.

float64 is required (strains of 1e-6 must keep ten digits): importing this package
switches on `jax_enable_x64`. It also switches on JAX's persistent compilation cache
(`_cache.setup_cache`: `jax_compilation_cache_dir` and the thresholds that cache every
program, each only where the user has not set it; `MEMBRANE_JAX_CACHE_DIR=off` leaves
them alone). This is the one place the package sets global JAX flags.
"""

import importlib.metadata

import jax as _jax

_jax.config.update("jax_enable_x64", True)

from ._cache import cache_dir as cache_dir  # noqa: E402
from ._cache import setup_cache as _setup_cache  # noqa: E402

_setup_cache()

from ._material import AbstractMaterial as AbstractMaterial  # noqa: E402
from ._material import Gent as Gent  # noqa: E402
from ._material import MooneyRivlin as MooneyRivlin  # noqa: E402
from ._material import NeoHookean as NeoHookean  # noqa: E402
from ._solution import RESULTS as RESULTS  # noqa: E402
from ._solution import Profiles as Profiles  # noqa: E402
from ._solution import Solution as Solution  # noqa: E402
from ._validate import CONTACT_LAWS as CONTACT_LAWS  # noqa: E402

# The solver, the fit and the sweep are imported on first use (PEP 562): they pull in
# optimistix, diffrax and lineax, which a process that only reads results, or prints
# `--help`, need not pay for.
_LAZY = {
    "solve": "_solve", "SolverError": "_solve",
    "sweep": "_sweep", "SweepResult": "_sweep",
    "fit": "_fit", "fit_batch": "_fit", "fit_contacts": "_fit", "fit_stiffness": "_fit",
    "compare_contacts": "_fit",
    "run_study": "_study", "merge_study": "_study", "read_study": "_study", "load_grid": "_study",
    "StudyReport": "_study", "StudyError": "_study",
    "plot_fit": "_fit", "FitResult": "_fit", "FitBatch": "_fit", "IdentifiabilityError": "_fit",
}  # fmt: skip
__all__ = sorted(
    ["AbstractMaterial", "Gent", "MooneyRivlin", "NeoHookean", "RESULTS", "Profiles", "Solution",
     "CONTACT_LAWS", "cache_dir", *_LAZY]
)  # fmt: skip


def __getattr__(name):
    if name in _LAZY:
        value = getattr(importlib.import_module(f".{_LAZY[name]}", __name__), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__():
    return sorted(set(globals()) | set(_LAZY))


__version__ = importlib.metadata.version("membrane_jax")
