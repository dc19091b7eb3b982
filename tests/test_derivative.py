"""One derivative: `jax.grad` of a concrete-input `solve` (its default mesh choice and
refinement, no `n_segments`) is the implicit derivative at the root `solve` returns,
checked against central differences of `solve` itself, on cases drawn from the
stability map's regimes: coarse and fine meshes, thin gravity layers, both contact
laws, gravity on and off, and cases near the fold."""

from __future__ import annotations

import jax
import membrane_jax as mj
import numpy as np
import pytest

STEP = 1e-4  # relative central-difference step
TOL = 2e-5  # relative agreement (the forces are accurate to ~1e-10)

# (label, contact, E, h0, depth, a, Re, rho)
CASES = [
    ("paper", "stick", 1e6, 1e-3, 6e-3, 5.5e-3, 0.05, 1000.0),
    ("paper-slip", "slip", 1e6, 1e-3, 6e-3, 5.5e-3, 0.05, 1000.0),
    ("no-gravity", "stick", 1e6, 1e-3, 2e-3, 5.5e-3, 0.05, 0.0),
    ("soft", "stick", 1e4, 1e-3, 6e-3, 5.5e-3, 0.05, 1000.0),
    ("soft-slip", "slip", 1e4, 1e-3, 1e-3, 5.5e-3, 0.05, 1000.0),
    ("stiff-deep", "stick", 1e8, 1e-3, 15e-3, 5.5e-3, 0.05, 1000.0),
    ("shallow", "stick", 1e6, 1e-3, 0.2e-3, 5.5e-3, 0.05, 1000.0),
    ("thin-box-layer", "stick", 3e3, 0.2e-3, 0.1e-3, 5.5e-3, 0.11, 1000.0),
    ("thin-box-layer-slip", "slip", 3e3, 0.2e-3, 0.1e-3, 5.5e-3, 0.11, 1000.0),
    ("thin-um", "stick", 1e6, 1e-3, 3e-6, 25e-3, 0.05, 1000.0),
    ("small-punch", "stick", 1e5, 1e-3, 5e-3, 1e-3, 0.05, 1000.0),
    ("small-punch-slip-deep", "slip", 1e6, 1e-4, 20e-3, 1e-3, 0.05, 0.0),
    ("near-fold", "stick", 1e3, 1e-3, 4e-3, 5.5e-3, 0.05, 1000.0),
    ("near-fold-slip", "slip", 1e3, 1e-3, 4e-3, 5.5e-3, 0.05, 1000.0),
    ("wide-punch", "stick", 1e5, 1e-3, 3e-3, 25e-3, 0.05, 1000.0),
    ("wide-punch-slip", "slip", 1e5, 1e-3, 3e-3, 25e-3, 0.05, 1000.0),
    ("thick", "stick", 1e5, 3e-3, 10e-3, 5.5e-3, 0.05, 1000.0),
    ("thin-sheet", "slip", 1e7, 1e-4, 8e-3, 5.5e-3, 0.05, 1000.0),
    ("mid", "stick", 3e5, 5e-4, 4e-3, 3e-3, 0.03, 1000.0),
    ("mid-slip", "slip", 3e5, 5e-4, 4e-3, 3e-3, 0.03, 1000.0),
    ("rounded", "rounded", 1e6, 1e-3, 6e-3, 5.5e-3, 0.05, 1000.0),
]
DEFAULT = {"paper", "no-gravity", "soft-slip"}


def _params():
    out = []
    for case in CASES:
        marks = () if case[0] in DEFAULT else pytest.mark.slow
        out.append(pytest.param(*case, id=case[0], marks=marks))
    return out


@pytest.mark.parametrize("label,contact,E,h0,depth,a,Re,rho", _params())
def test_grad_is_the_derivative_of_what_solve_returns(label, contact, E, h0, depth, a, Re, rho):
    kw = dict(contact=contact, a=a, Re=Re, rho=rho)
    sol = mj.solve(E=E, h0=h0, depth=depth, **kw)
    assert bool(sol.success)
    names = ("E", "h0", "depth")
    values = dict(E=E, h0=h0, depth=depth)

    def force(E, h0, depth):
        return mj.solve(E=E, h0=h0, depth=depth, **kw).force

    F, grads = jax.value_and_grad(force, argnums=(0, 1, 2))(E, h0, depth)
    assert float(F) == float(sol.force)
    for name, grad in zip(names, grads, strict=True):
        step = STEP * values[name]
        up = dict(values, **{name: values[name] + step})
        down = dict(values, **{name: values[name] - step})
        fd = (float(force(**up)) - float(force(**down))) / (2 * step)
        assert np.isfinite(float(grad))
        assert float(grad) == pytest.approx(fd, rel=TOL), (label, name)


def test_jacfwd_of_a_batch_is_diagonal():
    """jax.jacfwd over a concrete batch of depths: the per-case derivatives on the
    diagonal, zeros elsewhere."""
    depth = np.array([1e-3, 3e-3, 6e-3])

    def forces(d):
        return mj.solve(E=1e6, h0=1e-3, depth=d).force

    J = np.asarray(jax.jacfwd(forces)(depth))
    off = J - np.diag(np.diag(J))
    assert np.all(off == 0.0)
    assert np.all(np.diag(J) > 0.0)


def test_grad_runs_the_programs_solve_compiled():
    """`jax.grad` of a case that `solve` has just solved compiles only the derivative's
    programs: none of the forward solver's programs is compiled (or loaded) again. (Under
    `grad` JAX hands the programs inside a `custom_jvp` rule renamed copies, which missed
    every cache and cost 20-40 s a program.)"""
    import jax.monitoring

    names = {"solve": [], "grad": []}
    phase = ["solve"]

    def record(event, duration, fun_name="", **kwargs):
        if event == "/jax/core/compile/backend_compile_duration":
            names[phase[0]].append(fun_name)

    kw = dict(h0=1e-3, depth=6e-3, a=5.5e-3, Re=0.05, rho=1000.0)
    jax.clear_caches()  # so that the plain solve reports every program it runs
    jax.monitoring.register_event_duration_secs_listener(record)
    try:
        assert bool(mj.solve(E=1e6, **kw).success)
        phase[0] = "grad"
        assert np.isfinite(float(jax.grad(lambda E: mj.solve(E=E, **kw).force)(1e6)))
    finally:
        jax.monitoring.unregister_event_duration_listener(record)
    forward = {n for n in names["solve"] if "batch" in n}  # the batch driver's programs
    assert forward, names["solve"]
    assert not forward & set(names["grad"]), names["grad"]


def test_a_batch_across_chunks_is_its_lanes_solved_apart():
    """20 depths on one mesh run as two chunks of 16 lanes (the second padded): each
    lane's force, profile and `jacfwd` derivative equal those of the same depths solved
    as batches of their own chunk's lanes (the chunks are cut and joined lane for lane)."""
    depth = np.linspace(1e-3, 8e-3, 20)
    kw = dict(E=1e6, h0=1e-3, n_segments=32, rtol=1e-8)

    def forces(d):
        return mj.solve(depth=d, **kw).force

    parts = (slice(0, 16), slice(16, 20))
    J = np.diag(np.asarray(jax.jacfwd(forces)(depth)))
    full = mj.solve(depth=depth, profiles=True, **kw)
    assert bool(np.all(np.asarray(full.success)))
    assert np.all(J > 0.0)
    for part in parts:
        alone = mj.solve(depth=depth[part], profiles=True, **kw)
        np.testing.assert_array_equal(np.asarray(full.force)[part], np.asarray(alone.force))
        for name in ("r", "z", "T_s"):
            np.testing.assert_array_equal(np.asarray(getattr(full.profiles, name))[part],
                                          np.asarray(getattr(alone.profiles, name)))
        np.testing.assert_array_equal(J[part], np.diag(np.asarray(jax.jacfwd(forces)(depth[part]))))
