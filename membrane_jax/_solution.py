"""Result types: the solution of a (batch of) indentation problem(s)."""

from __future__ import annotations

import equinox as eqx
import numpy as np

from ._custom_types import Array

# The result codes, in order: (name, message). Names and messages are one table, so
# they cannot drift apart; `RESULTS.<name>` is the integer code.
_RESULT_TABLE = (
    ("successful", ""),
    (
        "no_convergence",
        "no convergence: the shooting Newton iteration and its continuation did not "
        "converge from the cold start (a numerical failure of this solver)",
    ),
    (
        "no_convergence_steep",
        "no convergence while the edge angle approached pi/2: the membrane is close to "
        "folding over the punch, where the model stops",
    ),
    (
        "edge_folded",
        "outside the model: the meridian angle reaches pi/2 (the membrane folds over "
        "the punch, at this depth or on the way to it); no number is returned",
    ),
    (
        "verification_failed",
        "verification failed: the converged state breaks the global vertical balance "
        "(first integral)",
    ),
    ("invalid_input", "invalid input: a parameter is non-finite or out of range"),
    (
        "boundary_layer_too_thin",
        "not attempted: the gravity boundary layer (width Re/k, k = sqrt(rho g / T)) is "
        "thinner than this solver resolves (k (Re - a) / Re > 6302, beyond 8192 shooting "
        "segments; a numerical limit of this solver, not of the model; pass "
        "n_segments=... to force a try)",
    ),
    (
        "mesh_too_coarse",
        "mesh too coarse: the estimated discretisation error is above rtol on the finest "
        "mesh tried (with a fixed n_segments, pass a larger one, or None to refine)",
    ),
    (
        "membrane_slack",
        "outside the model: with wrinkling='relaxed' the meridional tension reaches zero "
        "(the membrane is slack in both directions somewhere); no number is returned",
    ),
    (
        "wrinkles_unresolved",
        "wrinkling not resolved: more switches between taut and wrinkled membrane in one "
        "integration step than the solver locates (a numerical limit; pass a larger "
        "n_segments)",
    ),
)


class RESULTS:
    """Integer result codes carried by every lane, and their messages.

    `RESULTS.successful`, `RESULTS.edge_folded`, ... are the codes (ints);
    `RESULTS.names[code]` and `RESULTS.message(code)` their name and message.
    """

    names = tuple(name for name, _ in _RESULT_TABLE)
    messages = tuple(message for _, message in _RESULT_TABLE)
    successful: int
    no_convergence: int
    no_convergence_steep: int
    edge_folded: int
    verification_failed: int
    invalid_input: int
    boundary_layer_too_thin: int
    mesh_too_coarse: int
    membrane_slack: int
    wrinkles_unresolved: int

    @classmethod
    def message(cls, code: int) -> str:
        return cls.messages[int(code)]

    @classmethod
    def name(cls, code: int) -> str:
        return cls.names[int(code)]


for _code, (_name, _) in enumerate(_RESULT_TABLE):
    setattr(RESULTS, _name, _code)
del _code, _name


class Profiles(eqx.Module):
    """Distributions along the material radius, `0 <= R <= Re` (one row per case).

    Under the punch (`R < R0`): stick, `lam = 1`, `T = 0` (with a pre-stretch
    `T = C (1 - prestretch^-6)`, the flat state's tension); slip and rounded, the
    equibiaxial state `lam_s = lam_phi = a/R0`. Stretches are measured from the
    (pre-stretched) flat state; `R` is the radius there.

    **Fields:** `R` (m, material radius), `r` (m, deformed radius), `z` (m),
    `lam_s`, `lam_phi` (-), `T_s`, `T_phi` (N/m), `alpha` (rad), `wrinkle` (-): the
    wrinkled fraction of the hoop length, `1 - lam_phi / lam_n` with `lam_n` the natural
    hoop stretch of uniaxial tension (`lam_s^(-1/2)`, neo-Hookean), where the membrane
    is wrinkled (`wrinkling="relaxed"`), 0 where it is taut.
    """

    R: Array
    r: Array
    z: Array
    lam_s: Array
    lam_phi: Array
    T_s: Array
    T_phi: Array
    alpha: Array
    wrinkle: Array


class Solution(eqx.Module):
    """Solution of the indentation problem; arrays have the broadcast input shape.

    **Fields:**

    - `force`: total punch force `F = Fm + Fp` (N), eqs. 11–12.
    - `force_membrane`: `Fm = 2 pi a T_s(R0+) sin(alpha0)` (N).
    - `force_pressure`: `Fp = pi a^2 (P0 + rho g d)` (N).
    - `pressure`: the liquid pressure constant `P0` (Pa); `p(z) = P0 - rho g z`.
    - `R0`: material radius that ends at the punch edge (m); `a` for stick.
    - `edge_angle`: meridian angle `alpha(R0+)` (rad).
    - `edge_tension`: meridional tension `T_s(R0+)` (N/m).
    - `lam_s0`, `lam_phi0`: stretches at `R0+` (-), measured from the flat state (the
      pre-stretched one when `prestretch > 1`; the total stretch is `prestretch` times).
    - `min_hoop_tension`: minimum of `T_phi` over `R0 <= R <= Re` (N/m), sampled
      densely. With `wrinkling="taut"`, `wrinkled` is true where it is negative (the
      real membrane wrinkles there, and the taut answer is not the membrane's); with
      `wrinkling="relaxed"` it is >= 0, and `wrinkled` is true where the membrane has a
      wrinkled zone.
    - `wrinkled_zones`: `(..., 4, 2)`, the wrinkled zones `[R_start, R_end]` (m,
      material radius in the flat state), in order, NaN-padded (relaxed law only; NaN
      with the taut law); `n_wrinkled_zones` their count (int).
    - `first_integral_error`: largest relative violation of the global vertical
      balance `Q(R) + int pi rho g r^2 dz = F` along the membrane (-).
    - `success`, `result` (code, see `RESULTS`), `message` (property),
      `iterations` (residual evaluations of the damped Newton steps, the
      continuation's and every mesh's together).
    - `contact`: the edge law used ("stick", "slip" (A4) or "rounded").
    - `profiles`: `Profiles` when requested, else None.

    Values of failed lanes are NaN; check `success`.
    """

    force: Array
    force_membrane: Array
    force_pressure: Array
    pressure: Array
    R0: Array
    edge_angle: Array
    edge_tension: Array
    lam_s0: Array
    lam_phi0: Array
    min_hoop_tension: Array
    wrinkled: Array
    wrinkled_zones: Array
    n_wrinkled_zones: Array
    first_integral_error: Array
    success: Array
    result: Array
    iterations: Array
    contact: str = eqx.field(static=True)
    profiles: Profiles | None = None

    @property
    def message(self) -> np.ndarray:
        """Readable reason per case ("" where successful), as a numpy str array."""
        codes = np.asarray(self.result)
        out = np.vectorize(RESULTS.message, otypes=[object])(codes) if codes.size else codes
        return np.asarray(out, dtype=str).reshape(codes.shape)

    @property
    def force_pressure_ratio(self) -> Array:
        """`Fp / F` (-), the pressure's share of the force (paper Fig. 9)."""
        return self.force_pressure / self.force
