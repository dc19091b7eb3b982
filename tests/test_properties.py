"""Property-based tests (hypothesis) over the parameter box.

Every case either succeeds and then satisfies the exact identities of docs/model.md —
scaling law, global vertical balance (first integral), boundary conditions, volume —
or fails with a named reason and carries no number.
"""

from __future__ import annotations

import numpy as np
import pytest

hypothesis = pytest.importorskip("hypothesis")
import membrane_jax as mj  # noqa: E402
from hypothesis import HealthCheck, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

# One shooting configuration for every example, so one compiled program serves all;
# cases that need a finer mesh then fail with a named reason, which is allowed here.
N_SEGMENTS = 32

log_uniform = lambda lo, hi: st.floats(np.log10(lo), np.log10(hi)).map(lambda v: 10.0**v)

cases = st.fixed_dictionaries(
    {
        "E": log_uniform(3e3, 1e8),
        "h0": log_uniform(0.2e-3, 3e-3),
        "depth": log_uniform(0.1e-3, 15e-3),
        "ratio": st.floats(0.05, 0.3),
        "rho": st.sampled_from([0.0, 1000.0]),
        "contact": st.sampled_from(["stick", "slip", "rounded"]),
    }
)

SETTINGS = settings(
    max_examples=12,
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow],
    derandomize=True,
)


def _solve(case, profiles=True, scale=1.0):
    a = 5.5e-3
    return mj.solve(
        E=case["E"] * scale,
        h0=case["h0"] / scale,
        depth=case["depth"],
        contact=case["contact"],
        a=a,
        Re=a / case["ratio"],
        rho=case["rho"],
        throw=False,
        n_segments=N_SEGMENTS,
        profiles=profiles,
    )


@SETTINGS
@given(case=cases)
def test_success_implies_identities_or_named_failure(case):
    sol = _solve(case, profiles=True)
    code = int(sol.result)
    if not bool(sol.success):
        assert code != mj.RESULTS.successful
        assert str(sol.message)
        assert np.isnan(float(sol.force))
        return
    a, Re, d = 5.5e-3, 5.5e-3 / case["ratio"], case["depth"]
    F = float(sol.force)
    assert np.isfinite(F) and F > 0
    assert float(sol.force_membrane) + float(sol.force_pressure) == pytest.approx(F, rel=1e-12)
    # Global vertical balance along the whole membrane.
    assert float(sol.first_integral_error) < 1e-7
    prof = sol.profiles
    z, R, lam_phi = (np.asarray(v) for v in (prof.z, prof.R, prof.lam_phi))
    assert R[0] == 0.0 and R[-1] == pytest.approx(Re, rel=1e-14)
    assert abs(z[-1]) < 1e-9 * Re  # clamp: z = 0
    assert lam_phi[-1] == pytest.approx(1.0, abs=1e-9)  # clamp: lam_phi = 1
    assert z[0] == pytest.approx(-d, rel=1e-9)  # punch: z = -d
    # Volume: trapezoid over the dense profile (r dr form) is zero to the quadrature error.
    r = np.asarray(prof.r)
    over = R >= float(sol.R0)
    vol = np.pi * a**2 * (-d) + np.trapezoid(2 * np.pi * r[over] * z[over], r[over])
    assert abs(vol) < 1e-2 * np.pi * a**2 * d
    if case["contact"] == "stick":
        assert float(sol.R0) == pytest.approx(a, rel=1e-14)
    else:
        assert 0.5 * a <= float(sol.R0) < a
        assert float(sol.lam_phi0) == pytest.approx(a / float(sol.R0), rel=1e-12)


@SETTINGS
@given(case=cases, scale=st.floats(0.25, 4.0))
def test_force_depends_on_E_h0_only_through_their_product(case, scale):
    # With the same C = E h0 / 3 (and hence the same G) the force is identical.
    one, other = _solve(case), _solve(case, scale=scale)
    assert bool(one.success) == bool(other.success)
    if bool(one.success):
        assert float(other.force) == pytest.approx(float(one.force), rel=1e-9)
