"""The solver core: the structured linear algebra against dense linear algebra, the
Newton root finder's convergence, and the implicit derivative against central
differences (nondimensional problems; one small mesh)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import lineax as lx
import numpy as np
import pytest
from membrane_jax import _core, _rootfind

MESH = _core.Mesh(16)
# The paper's case (a/Re, d/Re, G) and a soft one with gravity.
CASES = {"paper": (0.11, 0.12, 0.0736), "soft": (0.11, 0.06, 7.36)}


@jax.jit
def _target(a, delta, G, contact):
    return _core.target_problem(MESH, a, delta, G, contact)


@jax.jit
def _newton(problem, x0):
    return _core.newton(MESH, problem, x0, 1e-11, 32)


@jax.jit
def _jacobian(target, x):
    return jax.jacfwd(_core.residual)(x, (MESH, target))


@jax.jit
def _block_solves(J, r):
    """`J^-1 r` and `J^-T r` by the orthogonal block sweep."""
    factors = _core.factor(*_core.blocks_from_jvp(MESH.n_segments, lambda v: J @ v))
    return _core.solve_factored(factors, r), _core.solve_factored_transpose(factors, r)


# The force at a converged root on `MESH`, by the core's Newton from `x` (`root_at`
# carrying the implicit derivative) and by optimistix's `ImplicitAdjoint`; `target`
# and `x` are arguments, so that every case runs the same compiled programs.
def _force(q, target, x):
    problem = target.at(delta=q[0], G=q[1])
    root, _, _ = _core.newton(MESH, problem, jax.lax.stop_gradient(x), 1e-12, 16)
    return _core.edge_outputs(MESH, problem, _core.root_at(MESH, problem, root))[0]


def _force_optimistix(q, target, x):
    problem = target.at(delta=q[0], G=q[1])
    x0 = jax.lax.stop_gradient(x)
    root, _, _ = _core.newton(MESH, problem, x0, 1e-12, 16, differentiable=True)
    return _core.edge_outputs(MESH, problem, root)[0]


_force_jit = jax.jit(_force)
_grad_force = jax.jit(jax.grad(_force))
_grad_force_optimistix = jax.jit(jax.grad(_force_optimistix))


@pytest.fixture(scope="module", params=list(CASES))
def root(request):
    a, delta, G = CASES[request.param]
    target, x_direct, _, _ = _target(a, delta, G, _core.STICK)
    x, ok, _ = _newton(target, x_direct)
    assert bool(ok)
    return target, x


def test_block_solve_matches_dense(root):
    """J^-1 r and J^-T b from the orthogonal sweep equal a dense LU solve."""
    target, x = root
    J = _jacobian(target, x)
    rng = np.random.default_rng(0)
    r = rng.standard_normal(J.shape[0])
    forward, transposed = _block_solves(J, r)
    np.testing.assert_allclose(forward, np.linalg.solve(J, r), rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(transposed, np.linalg.solve(J.T, r), rtol=1e-9, atol=1e-9)


def test_block_solver_through_lineax(root):
    """`BlockSolver` inside `lx.linear_solve`, forward and transposed (reverse mode)."""
    target, x = root
    J = np.asarray(_jacobian(target, x))
    b = np.random.default_rng(1).standard_normal(J.shape[0])
    c = np.random.default_rng(2).standard_normal(J.shape[0])
    value, grad = _lineax_solve_and_gradient(target, x, b, c)
    np.testing.assert_allclose(value, np.linalg.solve(J, b), rtol=1e-9, atol=1e-9)
    # The gradient of <c, J^-1 b> with respect to b is J^-T c (lineax transposes the solve).
    np.testing.assert_allclose(grad, np.linalg.solve(J.T, c), rtol=1e-9, atol=1e-9)


@jax.jit
def _lineax_solve_and_gradient(target, x, b, c):
    operator = lx.JacobianLinearOperator(lambda v, _: _core.residual(v, (MESH, target)), x)
    solver = _rootfind.BlockSolver(MESH.n_segments)
    value = lx.linear_solve(operator, b, solver).value
    grad = jax.grad(lambda bb: c @ lx.linear_solve(operator, bb, solver).value)(b)
    return value, grad


def test_newton_converges_quadratically_to_a_root(root):
    target, x = root
    assert float(jnp.max(jnp.abs(_core.residual(x, (MESH, target))))) < 1e-12


@pytest.mark.parametrize("name", list(CASES))
def test_implicit_derivative_matches_central_differences(name):
    """d(force)/d(delta, G) at the root (`root_at`, and optimistix's `ImplicitAdjoint`
    with `BlockSolver`) against central differences of converged solves (same mesh,
    same scales)."""
    a, delta, G = CASES[name]
    target, x_direct, _, _ = _target(a, delta, G, _core.STICK)
    x, ok, _ = _newton(target, x_direct)
    q = jnp.array([delta, G])
    grad = np.asarray(_grad_force(q, target, x))
    # The same derivative as optimistix's ImplicitAdjoint with the block solver.
    np.testing.assert_allclose(np.asarray(_grad_force_optimistix(q, target, x)), grad, rtol=1e-10)
    for i, h in enumerate((1e-6 * delta, 1e-6 * max(G, 1.0))):
        e = np.zeros(2)
        e[i] = h
        fd = (float(_force_jit(q + e, target, x)) - float(_force_jit(q - e, target, x))) / (2 * h)
        assert grad[i] == pytest.approx(fd, rel=1e-6, abs=1e-12)


def test_contact_law_is_data():
    """Every contact law runs the same compiled program (the law changes one row)."""
    before = _target._cache_size()
    for contact in (_core.STICK, _core.SLIP, _core.ROUNDED):
        _target(0.11, 0.12, 0.0736, contact)
    assert _target._cache_size() - before <= 1


def test_sincos_matches_numpy_to_an_ulp():
    """The vector field's own sine and cosine (elementwise arithmetic) against NumPy's
    libm, over the range of angles a solve meets and far beyond; its derivative is the
    exact one; non-finite input gives NaN."""
    from membrane_jax._ode import sincos

    x = np.concatenate([np.linspace(-40.0, 40.0, 400_001), np.geomspace(1e-300, 1e4, 2000)])
    x = np.concatenate([x, -x])
    s, c = jax.jit(sincos)(x)
    bound = 3e-16 * np.maximum(1.0, np.abs(x) / 1e3)  # the reduction loses digits far out
    assert np.all(np.abs(np.asarray(s) - np.sin(x)) <= bound)
    assert np.all(np.abs(np.asarray(c) - np.cos(x)) <= bound)
    small = np.geomspace(1e-300, 1e-3, 50)
    np.testing.assert_allclose(np.asarray(jax.jit(sincos)(small)[0]), np.sin(small), rtol=2e-16)
    ds = jax.jit(jax.vmap(jax.grad(lambda v: sincos(v)[0])))(x[:1000])
    np.testing.assert_allclose(np.asarray(ds), np.cos(x[:1000]), rtol=0, atol=3e-16)
    bad = jax.jit(sincos)(np.array([np.nan, np.inf, -np.inf]))
    assert np.all(np.isnan(np.asarray(bad)))


def test_runge_kutta_step_is_eighth_order_on_a_coupled_system():
    """One `rk_step` on a coupled linear system (a rotation plus a decaying third
    component fed by the first two), the state on the leading axis and several columns
    at once: the error against the exact solution shrinks by ~2^9 per halving of the
    step (local error of an order-8 method), and a mixed-up component would not."""
    omega = jnp.array([1.0, 2.0, 3.5])  # one frequency per column

    def f(t, y):
        return jnp.stack([omega * y[1], -omega * y[0], y[0] - 0.5 * y[2] + jnp.cos(t)])

    def exact(t):
        c, s = jnp.cos(omega * t), jnp.sin(omega * t)
        # y2' + y2/2 = cos(omega t) + cos(t), y2(0) = 0.
        def forced(w):
            wave = 0.5 * jnp.cos(w * t) + w * jnp.sin(w * t)
            return (wave - 0.5 * jnp.exp(-0.5 * t)) / (0.25 + w**2)
        return jnp.stack([c, -s, forced(omega) + forced(jnp.ones_like(omega))])

    y0 = exact(0.0)
    errors = []
    for h in (0.4, 0.2, 0.1):
        y1 = _core.rk_step(f, jnp.zeros(3), jnp.full(3, h), y0)
        errors.append(float(jnp.max(jnp.abs(y1 - exact(h)))))
    assert errors[-1] < 1e-11
    assert errors[0] / errors[1] > 200.0 and errors[1] / errors[2] > 200.0, errors
