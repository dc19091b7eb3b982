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

from ._fit import FitBatch as FitBatch  # noqa: E402
from ._fit import FitResult as FitResult  # noqa: E402
from ._fit import IdentifiabilityError as IdentifiabilityError  # noqa: E402
from ._fit import fit as fit  # noqa: E402
from ._fit import fit_batch as fit_batch  # noqa: E402
from ._fit import fit_contacts as fit_contacts  # noqa: E402
from ._fit import fit_stiffness as fit_stiffness  # noqa: E402
from ._fit import plot_fit as plot_fit  # noqa: E402
from ._material import AbstractMaterial as AbstractMaterial  # noqa: E402
from ._material import Gent as Gent  # noqa: E402
from ._material import MooneyRivlin as MooneyRivlin  # noqa: E402
from ._material import NeoHookean as NeoHookean  # noqa: E402
from ._solution import RESULTS as RESULTS  # noqa: E402
from ._solution import Profiles as Profiles  # noqa: E402
from ._solution import Solution as Solution  # noqa: E402
from ._solve import SolverError as SolverError  # noqa: E402
from ._solve import solve as solve  # noqa: E402
from ._sweep import SweepResult as SweepResult  # noqa: E402
from ._sweep import sweep as sweep  # noqa: E402
from ._validate import CONTACT_LAWS as CONTACT_LAWS  # noqa: E402

__version__ = importlib.metadata.version("membrane_jax")
