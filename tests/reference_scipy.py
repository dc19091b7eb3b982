"""Independent reference solver for the membrane indentation problem (test use only).

Solves the boundary-value problem of ``docs/model.md`` (neo-Hookean
membrane on an incompressible liquid, indented by a flat punch; contact laws
``"stick"``, ``"slip"`` (A4) and ``"rounded"``; pressure ``p = P0 - rho g z``;
volume constraint in the ``dr`` form; optional equibiaxial pre-stretch ``lam_pre >= 1``
before clamping) with ``scipy.integrate.solve_bvp``
(4th-order collocation), not by shooting, and without autodiff.

Method
------
* Nondimensional form: lengths by ``Re``, tensions by ``C = E h0 / 3``, pressure by
  ``C / Re``, force by ``C Re``; gravity number ``G = rho g Re^2 / C``.
* State ``(e_s, e_phi, alpha, z, V)`` with strains ``e = lam - 1`` (precision at small
  depth, where ``lam - 1 ~ (d/Re)^2``) and the swept volume ``V`` as an extra ODE state
  (``dV/dR = 2 pi r z lam_s cos(alpha)``, ``V(R0) = 0``). Internally the states are
  further divided by their expected magnitudes (``(d/Re)^2`` for strains, ``d/Re`` for
  ``alpha``, ``z``, ``V``) and ``P0`` by ``(d/Re)^3 + G d/Re (+ T0 d/Re)``, so that
  solve_bvp's tolerance is a relative one.
* ``R in [R0, 1]`` is mapped onto a fixed ``s in [0, 1]``, ``R = R0 + (1 - R0) s``,
  so that ``R0`` (slip, rounded) is a solve_bvp unknown parameter next to ``P0``.
* Neo-Hookean tensions and their partial derivatives are written out by hand.
* Pre-stretch ``k = lam_pre`` (``prestretch``; 1: none): ``R`` is the radius in the
  pre-stretched flat state and ``lam``, ``e`` are measured from it, so the ODEs and
  boundary conditions keep their form; the tensions are the neo-Hookean law's at the
  total stretches ``L = k lam`` (total strains ``(k - 1) + k e``, and
  ``L_s - L_phi = k (e_s - e_phi)`` without cancellation), their derivatives in ``lam``
  carry the factor ``k``. ``E``, ``h0`` (hence ``C``) are the stress-free membrane's.
  The flat state carries ``T0 = 1 - k^-6``, so the pressure scale gains a ``T0 d`` term.
* Wrinkling (``wrinkling="relaxed"``): Pipkin's relaxed (tension-field) law. Where the
  taut hoop tension is negative the membrane is wrinkled: ``T_phi = 0`` and
  ``T_s = T_w(L_s) = L_s^(3/2) - L_s^(-3/2)`` (uniaxial tension, natural hoop stretch
  ``L_s^(-1/2)``), independent of ``lam_phi``; elementwise with ``np.where``. The law
  has a kink (tensions continuous, derivatives not), so ``e_s'`` jumps at a switch
  point; solve_bvp's C1 collocation cubic cannot follow such a jump inside an interval
  (its relative residual there stays O(1) however small the interval: mesh refinement
  alone does not converge). The relaxed problem is therefore solved as a multipoint
  BVP (``_Segmented``): ``[R0, 1]`` cut at the switch points, which are unknown
  parameters fixed by ``taut T_phi = 0``, each segment with its law held fixed and its
  own copy of the states, continuous across the interfaces. The zones come from the
  (loose) taut solution and are re-derived from the relaxed one until they agree; a
  taut solution that is nowhere compressive is the relaxed one and is returned as is.
* Boundary conditions: at ``R0``: ``z = -d``, ``V = 0`` and the contact law (stick:
  ``R0 = a``, ``lam_phi = 1``; slip: ``lam_phi = a/R0`` and A4,
  ``1 - L^-6 = T_s cos(alpha)`` with the flat part's total stretch ``L = k lam_phi``;
  rounded: ``lam_phi = lam_s = a/R0``); at ``R = 1``: ``z = 0``, ``lam_phi = 1``,
  ``V(1) + pi a^2 z(R0) = 0``.
* Initial guess: parabola ``z = c1 R^2 + c2 R + c3`` through ``z(R0) = -d``, ``z(1) = 0``
  with zero volume change; ``alpha`` from its slope, ``lam_s = 1 + mean(z'^2)/2``,
  ``lam_phi = 1``; ``P0`` from a least-squares fit of normal equilibrium to that guess
  (with the tensions of the pre-stretched law).
  If the direct solve fails, continuation in ``G`` (from 0 to the target, adaptive
  steps), with depth continuation at ``G = 0`` as the fallback seed.
* Mesh: a few hundred nodes clustered at both ends (cosine spacing); ``max_nodes`` 1e5.

Tightening: the first solve uses ``tol = 1e-6``; the tolerance is then lowered by decades
to the requested one, each time rescaling the states by their measured magnitudes (soft
membranes have strains far above ``(d/Re)^2``). ``success`` is True only when solve_bvp
returned status 0 at the requested tolerance and ``|alpha| < pi/2`` everywhere (a folded
membrane is outside the model; ``folded=True``).
"""

from __future__ import annotations

import numpy as np
from scipy.integrate import solve_bvp
from scipy.optimize import brentq

__all__ = ["reference_solve", "reference_profile"]

_CONTACTS = ("stick", "slip", "rounded")
_WRINKLING = ("taut", "relaxed")


# --------------------------------------------------------------------------- material
def _total(es, ep, k):
    """Total strains ``L - 1`` (from the stress-free state) from the strains ``e``
    relative to the state pre-stretched by ``k``: ``L = k (1 + e)``."""
    return (k - 1.0) + k * es, (k - 1.0) + k * ep


def _taut_tensions(es, ep, k=1.0):
    """Nondimensional neo-Hookean tensions (T_s, T_phi) from strains e = lam - 1
    relative to the state pre-stretched equibiaxially by ``k`` (the law is evaluated at
    the total stretches ``L = k lam``)."""
    Es, Ep = _total(es, ep, k)
    Ls = 1.0 + Es
    Lp = 1.0 + Ep
    dsp = k * (es - ep)  # L_s - L_phi, without the cancellation of Es - Ep
    m = Es + Ep + Es * Ep  # L_s L_phi - 1
    vol = m * (3.0 + 3.0 * m + m * m) / (1.0 + m) ** 3  # 1 - 1/(L_s L_phi)^3
    T_s = dsp / Lp + vol
    T_phi = -dsp / Ls + vol
    return T_s, T_phi


def _wrinkled_tension(es, k=1.0):
    """Uniaxial (tension-field) meridional tension ``T_w = L^(3/2) - L^(-3/2)`` at the
    total meridional stretch ``L = k lam_s`` (natural hoop stretch ``L^(-1/2)``, where
    ``T_phi = 0``), written ``(L^3 - 1) / L^(3/2)`` with ``L^3 - 1 = E (3 + 3 E + E^2)``,
    ``E = L - 1``, without cancellation at small strain; and its derivative with respect
    to ``lam_s`` (relative to the pre-stretched state), ``k 1.5 (L^(1/2) + L^(-5/2))``."""
    Es = (k - 1.0) + k * es
    Ls = 1.0 + Es
    T_w = Es * (3.0 + 3.0 * Es + Es * Es) / Ls**1.5
    dTw_dls = k * 1.5 * (np.sqrt(Ls) + Ls**-2.5)
    return T_w, dTw_dls


def _wrinkled(es, ep, k=1.0):
    """Where Pipkin's relaxed law is the wrinkled one: the taut hoop tension is < 0."""
    return _taut_tensions(es, ep, k)[1] < 0.0


def _tensions(es, ep, k=1.0, relaxed=False):
    """Nondimensional tensions (T_s, T_phi): the neo-Hookean (taut) law, or with
    ``relaxed`` Pipkin's relaxed (tension-field) law, which replaces them where the taut
    hoop tension is negative by ``(T_w(L_s), 0)`` (see :func:`_wrinkled_tension`)."""
    T_s, T_phi = _taut_tensions(es, ep, k)
    if not relaxed:
        return T_s, T_phi
    w = T_phi < 0.0
    T_w, _ = _wrinkled_tension(es, k)
    return np.where(w, T_w, T_s), np.where(w, 0.0, T_phi)


def _tension_diff(es, ep, k=1.0, relaxed=False):
    """T_phi - T_s = (L_phi - L_s) (1/L_s + 1/L_phi), with L_phi - L_s = k (e_phi - e_s);
    with ``relaxed``, ``-T_w`` where wrinkled."""
    Es, Ep = _total(es, ep, k)
    diff = k * (ep - es) * (1.0 / (1.0 + Es) + 1.0 / (1.0 + Ep))
    if not relaxed:
        return diff
    T_w, _ = _wrinkled_tension(es, k)
    return np.where(_wrinkled(es, ep, k), -T_w, diff)


def _dTs(es, ep, k=1.0, relaxed=False):
    """Partial derivatives dT_s/dlam_s and dT_s/dlam_phi (nondimensional) with respect to
    the stretches relative to the pre-stretched state: ``k`` times those of the law at
    the total stretches (chain rule). With ``relaxed``, where wrinkled: ``dT_w/dlam_s``
    and 0 (the wrinkled tension does not depend on ``lam_phi``)."""
    Es, Ep = _total(es, ep, k)
    Ls = 1.0 + Es
    Lp = 1.0 + Ep
    dTs_dls = k * (1.0 / Lp + 3.0 / (Ls**4 * Lp**3))
    dTs_dlp = k * (-Ls / Lp**2 + 3.0 / (Ls**3 * Lp**4))
    if not relaxed:
        return dTs_dls, dTs_dlp
    w = _wrinkled(es, ep, k)
    _, dTw_dls = _wrinkled_tension(es, k)
    return np.where(w, dTw_dls, dTs_dls), np.where(w, 0.0, dTs_dlp)


def _switched_law(es, ep, k, w):
    """The relaxed law with the wrinkled set ``w`` given (held fixed on a segment of the
    multipoint problem, instead of the sign test): ``(T_s, T_phi, T_phi - T_s,
    dT_s/dlam_s, dT_s/dlam_phi)``, the taut law's where ``w`` is False."""
    T_s, T_phi = _taut_tensions(es, ep, k)
    diff = _tension_diff(es, ep, k)
    dls, dlp = _dTs(es, ep, k)
    T_w, dTw = _wrinkled_tension(es, k)
    return (np.where(w, T_w, T_s), np.where(w, 0.0, T_phi), np.where(w, -T_w, diff),
            np.where(w, dTw, dls), np.where(w, 0.0, dlp))


def _flat_tension(k):
    """Tension ``1 - k^-6`` of the flat state stretched equibiaxially by ``k`` in total."""
    return -np.expm1(-6.0 * np.log(k))


# --------------------------------------------------------------------------- problem
class _Problem:
    """Nondimensional BVP on s in [0, 1] with scaled states."""

    def __init__(self, contact, a, d, G, scale=None, SP=None, k=1.0, wrinkling="taut"):
        self.contact = contact
        self.wrinkling = wrinkling
        self.relaxed = wrinkling == "relaxed"  # Pipkin's tension-field law
        self.a = a
        self.d = d
        self.G = G
        self.k = k  # pre-stretch lam_pre
        self.T0 = _flat_tension(k)  # tension of the flat pre-stretched state
        # magnitudes used to scale states and the pressure parameter: a priori from the
        # small-depth asymptotics, or measured from a previous solution
        if scale is None:
            scale = np.array([d * d, d * d, d, d, d])
        self.scale = np.asarray(scale, dtype=float)[:, None]
        self.S1 = d
        self.S2 = d * d
        # P0 ~ d^3 + G d without pre-stretch; a pre-tension T0 adds ~ T0 d
        self.SP = self._SP_apriori(G) if SP is None else SP

    def _SP_apriori(self, G):
        d = self.d
        SP = d**3 + G * d
        if self.T0 != 0.0:
            SP = SP + self.T0 * d
        return SP

    def rescaled(self, sol=None, G=None):
        """Same problem (optionally another G) with scales measured from ``sol``."""
        G = self.G if G is None else G
        if sol is None:
            return _Problem(self.contact, self.a, self.d, G, self.scale[:, 0], self.SP, self.k,
                            self.wrinkling)
        y = sol.y * self.scale
        mag = np.max(np.abs(y), axis=1)
        floor = np.array([self.d**2, self.d**2, self.d, self.d, self.d]) * 1e-3
        P0 = abs(sol.p[0] * self.SP)
        SP = max(P0, 1e-3 * self._SP_apriori(G))
        return _Problem(self.contact, self.a, self.d, G, np.maximum(mag, floor), SP, self.k,
                        self.wrinkling)

    # parameters: p[0] = P0 / SP, (p[1] = R0 for slip / rounded)
    def R0(self, p):
        return self.a if self.contact == "stick" else p[1]

    def params_ok(self, p):
        return self.contact == "stick" or 0.0 < p[1] < 1.0

    def nodes(self, sol):
        """Material radii and physical states ``(R, y)`` at the mesh nodes."""
        R0 = self.R0(sol.p)
        return R0 + (1.0 - R0) * sol.x, sol.y * self.scale

    def states(self, sol, R):
        """Physical states at material radii ``R`` (clipped to ``[R0, 1]``)."""
        R0 = self.R0(sol.p)
        L = 1.0 - R0
        s = np.clip((R - R0) / L, 0.0, 1.0)
        return sol.sol(s) * self.scale

    def rhs_R(self, R, y, P0, w=None):
        """dy/dR in physical nondimensional variables y = (es, ep, alpha, z, V); ``w``
        (relaxed law only): the wrinkled set held fixed, else from the sign test."""
        es, ep, alpha, z, _ = y
        ls = 1.0 + es
        lp = 1.0 + ep
        r = R * lp
        if w is None:
            T_s, T_phi = _tensions(es, ep, self.k, self.relaxed)
            dTs_dls, dTs_dlp = _dTs(es, ep, self.k, self.relaxed)
            T_diff = _tension_diff(es, ep, self.k, self.relaxed)  # T_phi - T_s
        else:
            T_s, T_phi, T_diff, dTs_dls, dTs_dlp = _switched_law(es, ep, self.k, w)
        sa = np.sin(alpha)
        ca = np.cos(alpha)
        pres = P0 - self.G * z
        # lam_s cos(alpha) - lam_phi written without cancellation
        dep = (es - ep - 2.0 * ls * np.sin(0.5 * alpha) ** 2) / R
        dz = ls * sa
        dalpha = -ls * (pres + T_phi * sa / r) / T_s
        des = (ls * ca * T_diff / r - dTs_dlp * dep) / dTs_dls
        dV = 2.0 * np.pi * r * z * ls * ca
        return np.array([des, dep, dalpha, dz, dV])

    def fun(self, s, Y, p):
        R0 = self.R0(p)
        L = 1.0 - R0
        R = R0 + L * s
        y = Y * self.scale
        dy = self.rhs_R(R, y, p[0] * self.SP)
        return L * dy / self.scale

    def bc(self, Ya, Yb, p):
        return self._bc_ends(Ya * self.scale[:, 0], Yb * self.scale[:, 0], p)

    def _bc_ends(self, ya, yb, p):
        """Boundary residuals at R0 and R = 1 from the physical end states."""
        a, d = self.a, self.d
        es0, ep0, alpha0, z0, V0 = ya
        res = [
            (z0 + d) / self.S1,
            V0 / self.S1,
            yb[3] / self.S1,
            yb[1] / self.S2,
            (yb[4] + np.pi * a * a * z0) / self.S1,
        ]
        if self.contact == "stick":
            res.append(ep0 / self.S2)
        else:
            R0 = p[1]
            lam = a / R0
            res.append((1.0 + ep0 - lam) / self.S2)
            if self.contact == "slip":
                T_s, _ = _tensions(es0, ep0, self.k, self.relaxed)
                # 1 - L^-6 of the flat part, total stretch L = k lam_phi
                T_minus = -np.expm1(-6.0 * (np.log(self.k) + np.log1p(ep0)))
                res.append((T_minus - T_s * np.cos(alpha0)) / self.S2)
            else:  # rounded
                res.append((es0 - ep0) / self.S2)
        return np.array(res)


class _Segmented(_Problem):
    """The relaxed problem as a multipoint BVP: ``[R0, 1]`` cut at the switch points
    ``R0 < R_1 < ... < R_{n-1} < 1`` into ``n`` segments, each with its law held fixed
    (``laws[j]``: wrinkled or taut), each mapped onto ``s in [0, 1]`` with its own copy of
    the five states (stacked: ``5 n`` rows, one mesh). The ``R_j`` are unknown parameters
    (after ``P0``, ``R0``); at each interface the states are continuous and the taut hoop
    tension is zero, so that every segment's right-hand side is smooth (the kink of the
    relaxed law sits exactly at a mesh end, where solve_bvp's C1 collocation polynomial
    is not asked to follow it)."""

    def __init__(self, contact, a, d, G, laws, scale=None, SP=None, k=1.0):
        super().__init__(contact, a, d, G, scale, SP, k, "relaxed")
        self.laws = tuple(bool(w) for w in laws)
        self.n = len(self.laws)
        self.nb = 1 if contact == "stick" else 2  # P0 (, R0) before the switch points
        self.scale5 = self.scale
        self.scale = np.tile(self.scale5, (self.n, 1))

    def rescaled(self, sol=None, G=None):
        G = self.G if G is None else G
        if sol is None:
            return _Segmented(self.contact, self.a, self.d, G, self.laws, self.scale5[:, 0],
                              self.SP, self.k)
        _, y = self.nodes(sol)
        mag = np.max(np.abs(y), axis=1)
        floor = np.array([self.d**2, self.d**2, self.d, self.d, self.d]) * 1e-3
        P0 = abs(sol.p[0] * self.SP)
        SP = max(P0, 1e-3 * self._SP_apriori(G))
        return _Segmented(self.contact, self.a, self.d, G, self.laws, np.maximum(mag, floor),
                          SP, self.k)

    def bounds(self, p):
        return np.concatenate([[self.R0(p)], np.asarray(p[self.nb:], dtype=float), [1.0]])

    def params_ok(self, p):
        B = self.bounds(p)
        return bool(B[0] > 0.0 and np.all(np.diff(B) > 0.0))

    def nodes(self, sol):
        B = self.bounds(sol.p)
        y = sol.y * self.scale
        R = np.concatenate([B[j] + (B[j + 1] - B[j]) * sol.x for j in range(self.n)])
        y = np.concatenate([y[5 * j:5 * j + 5] for j in range(self.n)], axis=1)
        return R, y

    def states(self, sol, R):
        B = self.bounds(sol.p)
        R = np.asarray(R, dtype=float)
        j = np.clip(np.searchsorted(B, R, side="right") - 1, 0, self.n - 1)
        s = np.clip((R - B[j]) / (B[j + 1] - B[j]), 0.0, 1.0)
        Y = sol.sol(s) * self.scale
        rows = 5 * j[None, :] + np.arange(5)[:, None]
        return np.take_along_axis(Y, rows, axis=0)

    def fun(self, s, Y, p):
        B = self.bounds(p)
        y = Y * self.scale
        P0 = p[0] * self.SP
        out = np.empty_like(y)
        for j, w in enumerate(self.laws):
            L = B[j + 1] - B[j]
            out[5 * j:5 * j + 5] = L * self.rhs_R(B[j] + L * s, y[5 * j:5 * j + 5], P0, w)
        return out / self.scale

    def bc(self, Ya, Yb, p):
        sc = self.scale5[:, 0]
        res = [self._bc_ends(Ya[:5] * sc, Yb[-5:] * sc, p)]
        for j in range(self.n - 1):
            left, right = Yb[5 * j:5 * j + 5], Ya[5 * j + 5:5 * j + 10]
            es, ep = left[0] * sc[0], left[1] * sc[1]
            res.append(left - right)  # continuity (scaled states)
            res.append([_taut_tensions(es, ep, self.k)[1] / sc[0]])  # switch: taut T_phi = 0
        return np.concatenate(res)

    def guess_from(self, prob, sol, B, s):
        """Initial guess from a solution ``sol`` of ``prob`` and switch points ``B``."""
        Y = np.vstack([prob.states(sol, B[j] + (B[j + 1] - B[j]) * s) for j in range(self.n)])
        p = [sol.p[0] * prob.SP / self.SP] + ([] if self.contact == "stick" else [B[0]])
        return Y / self.scale, np.array(p + list(B[1:-1]))


def _zones(prob, sol, rel=1e-8):
    """Wrinkled zones of a solution: the laws (wrinkled or not) of the segments between
    sign changes of the taut hoop tension at the nodes (nodes with ``|T_phi| <= rel
    max|T_s|`` are left out, so that the zeros at switch points do not count), and the
    bounds ``[R0, switches (linear interpolation), 1]``."""
    R, y = prob.nodes(sol)
    order = np.argsort(R, kind="stable")
    R, y = R[order], y[:, order]
    T_s, T_phi = _taut_tensions(y[0], y[1], prob.k)
    keep = np.abs(T_phi) > rel * np.max(np.abs(T_s))
    R, T = R[keep], T_phi[keep]
    if R.size == 0:
        return (False,), np.array([prob.R0(sol.p), 1.0])
    w = T < 0.0
    laws, B = [bool(w[0])], [prob.R0(sol.p)]
    for i in np.nonzero(w[1:] != w[:-1])[0]:
        B.append(R[i] - T[i] * (R[i + 1] - R[i]) / (T[i + 1] - T[i]))
        laws.append(bool(w[i + 1]))
    B.append(1.0)
    return tuple(laws), np.array(B)


def _hoop_violation(prob, sol):
    """Largest taut hoop tension of the wrong sign for the law used (relative to
    max |T_s|): 0 for a consistent relaxed solution (up to the switch conditions)."""
    if not isinstance(prob, _Segmented):
        _, y = prob.nodes(sol)
        T_s, T_phi = _taut_tensions(y[0], y[1], prob.k)
        return float(max(0.0, -np.min(T_phi)) / np.max(np.abs(T_s)))
    worst, Tmax = 0.0, 0.0
    y = sol.y * prob.scale
    for j, w in enumerate(prob.laws):
        T_s, T_phi = _taut_tensions(y[5 * j], y[5 * j + 1], prob.k)
        Tmax = max(Tmax, np.max(np.abs(T_s)))
        worst = max(worst, np.max(T_phi) if w else -np.min(T_phi))
    return float(max(worst, 0.0) / Tmax)


# --------------------------------------------------------------------------- guess
def _mesh(n):
    t = np.linspace(0.0, 1.0, n)
    return 0.5 * (1.0 - np.cos(np.pi * t))


def _parabola(R0, a, d):
    """z = c1 R^2 + c2 R + c3 on [R0, 1]: z(R0) = -d, z(1) = 0, zero volume change."""
    # rows: z(R0) = -d ; z(1) = 0 ; int_R0^1 2 pi R z dR - pi a^2 d = 0
    A = np.array(
        [
            [R0**2, R0, 1.0],
            [1.0, 1.0, 1.0],
            [
                2 * np.pi * (1 - R0**4) / 4,
                2 * np.pi * (1 - R0**3) / 3,
                2 * np.pi * (1 - R0**2) / 2,
            ],
        ]
    )
    b = np.array([-d, 0.0, np.pi * a * a * d])
    return np.linalg.solve(A, b)


def _initial_guess(prob, s):
    a, d = prob.a, prob.d
    # first pass with R0 = a to estimate the edge slope (slip / rounded R0 guess)
    c = _parabola(a, a, d)
    slope0 = 2 * c[0] * a + c[1]
    if prob.contact == "stick":
        R0 = a
    else:
        R0 = a / (1.0 + 0.5 * slope0**2)
        c = _parabola(R0, a, d)
    L = 1.0 - R0
    R = R0 + L * s
    z = c[0] * R**2 + c[1] * R + c[2]
    zp = 2 * c[0] * R + c[1]
    zpp = 2 * c[0]
    alpha = np.arctan(zp)
    # the geometric stretch 1 + z'^2/2, averaged: a local z'^2/2 makes T_s vary by
    # orders of magnitude along R, and solve_bvp then diverges (stick)
    es = np.full_like(R, np.mean(0.5 * zp**2))
    if prob.contact == "stick":
        ep = np.zeros_like(R)
    else:
        ep0 = a / R0 - 1.0
        ep = ep0 * (1.0 - s)
        if prob.contact == "rounded":
            es = es + (ep0 - es[0]) * (1.0 - s) ** 2
    ls = 1.0 + es
    lp = 1.0 + ep
    r = R * lp
    # V from the guess (trapezoid in R) so that V(R0) = 0
    integrand = 2 * np.pi * r * z * ls * np.cos(alpha)
    V = np.concatenate([[0.0], np.cumsum(0.5 * (integrand[1:] + integrand[:-1]) * np.diff(R))])
    T_s, T_phi = _tensions(es, ep, prob.k, prob.relaxed)
    dalpha_dR = zpp / (1.0 + zp**2)
    # normal equilibrium: P0 - G z = -T_s alpha'/lam_s - T_phi sin(alpha)/r
    P0 = np.mean(-T_s * dalpha_dR / ls - T_phi * np.sin(alpha) / r + prob.G * z)
    y = np.vstack([es, ep, alpha, z, V])
    p = [P0 / prob.SP] + ([] if prob.contact == "stick" else [R0])
    return y / prob.scale, np.array(p)


# --------------------------------------------------------------------------- solve
def _run(prob, s, Y, p, tol, max_nodes):
    try:
        with np.errstate(all="ignore"):
            sol = solve_bvp(
                prob.fun, prob.bc, s, Y, p=p, tol=tol, bc_tol=tol, max_nodes=max_nodes
            )
    except (ValueError, np.linalg.LinAlgError, FloatingPointError):
        return None
    if not np.all(np.isfinite(sol.y)) or not np.all(np.isfinite(sol.p)):
        return None
    if not prob.params_ok(sol.p):
        return None
    return sol


def _transfer(sol_old, prob_old, prob_new, x=None):
    """Initial guess for ``prob_new`` from a solution of ``prob_old`` (other scales),
    on the old mesh or, if ``x`` is given, interpolated onto ``x``."""
    if x is None:
        x, y = sol_old.x, sol_old.y * prob_old.scale
    else:
        y = sol_old.sol(x) * prob_old.scale
    p = np.array(sol_old.p, dtype=float)
    p[0] = p[0] * prob_old.SP / prob_new.SP
    return x, y / prob_new.scale, p


def _ok(sol):
    return sol is not None and sol.status == 0


def _depth_continuation(contact, a, d, G, s, tol, max_nodes, log, k=1.0, wrinkling="taut"):
    """Solve at d/8 from the parabolic guess, then step the depth up to d."""
    frac, step = 1.0 / 8.0, 1.0 / 8.0
    prob = _Problem(contact, a, d * frac, G, k=k, wrinkling=wrinkling)
    sol = _run(prob, s, *_initial_guess(prob, s), tol, max_nodes)
    log.append(("depth", G, d * frac, _ok(sol)))
    if not _ok(sol):
        return None, None
    while frac < 1.0:
        f_new = min(1.0, frac + step)
        prob_new = _Problem(contact, a, d * f_new, G, k=k, wrinkling=wrinkling)
        sol_new = _run(prob_new, *_transfer(sol, prob, prob_new), tol, max_nodes)
        log.append(("depth", G, d * f_new, _ok(sol_new)))
        if _ok(sol_new):
            prob, sol, frac = prob_new, sol_new, f_new
            step *= 1.5
        else:
            step *= 0.5
            if step < 1e-3:
                return None, None
    return prob, sol


def _gravity_continuation(prob, sol, G, tol, max_nodes, log):
    """From a solution at G = 0, raise G geometrically (adaptive steps) to the target."""
    G_cur = 0.0
    lo = min(G, 1e-4)
    G_next = lo
    factor = (G / lo) ** (1.0 / 4.0) if G > lo else 1.0
    while True:
        prob_new = prob.rescaled(sol, G=G_next)
        sol_new = _run(prob_new, *_transfer(sol, prob, prob_new), tol, max_nodes)
        log.append(("G", G_next, prob.d, _ok(sol_new)))
        if _ok(sol_new):
            prob, sol, G_cur = prob_new, sol_new, G_next
            if G_cur >= G:
                return prob, sol
            factor = factor**1.5 if factor > 1 else factor
            G_next = min(G, G_cur * factor)
        else:
            if G_cur == 0.0:
                return None, None
            factor = np.sqrt(factor)
            if factor < 1.0 + 1e-3:
                return None, None
            G_next = min(G, G_cur * factor)


def _solve_nd(contact, a, d, G, tol, n_nodes, max_nodes, log, k=1.0, wrinkling="taut"):
    """Two stages: a loose solve (direct, else continuation), then tighten to ``tol``."""
    s = _mesh(n_nodes)
    tol_loose = max(tol, 1e-6)
    prob = _Problem(contact, a, d, G, k=k, wrinkling=wrinkling)
    sol = _run(prob, s, *_initial_guess(prob, s), tol_loose, max_nodes)
    log.append(("direct", G, d, _ok(sol)))
    if not _ok(sol):
        prob0 = _Problem(contact, a, d, 0.0, k=k, wrinkling=wrinkling)
        sol0 = _run(prob0, s, *_initial_guess(prob0, s), tol_loose, max_nodes)
        log.append(("G=0", 0.0, d, _ok(sol0)))
        if not _ok(sol0):
            prob0, sol0 = _depth_continuation(
                contact, a, d, 0.0, s, tol_loose, max_nodes, log, k, wrinkling
            )
        if sol0 is None:
            return prob, sol, False, None
        if G == 0.0:
            prob, sol = prob0, sol0
        else:
            prob_c, sol_c = _gravity_continuation(prob0, sol0, G, tol_loose, max_nodes, log)
            if sol_c is None:
                return prob, sol, False, None
            prob, sol = prob_c, sol_c
    if tol_loose == tol:
        return prob, sol, _ok(sol), (tol if _ok(sol) else None)
    return _tighten(prob, sol, s, tol_loose, tol, max_nodes, log)


def _tighten(prob, sol, s, tol_loose, tol, max_nodes, log):
    """From a solution converged at ``tol_loose``, tighten to ``tol``."""
    d = prob.d
    # tighten by decades, with states rescaled to their measured magnitudes; on failure
    # keep the last converged (looser) solution and report the tolerance it met
    ladder = []
    t = tol_loose / 10.0
    while t > tol * 1.0001:
        ladder.append(t)
        t /= 10.0
    ladder.append(tol)
    tol_met = tol_loose
    for i, t in enumerate(ladder):
        prob_new = prob.rescaled(sol)
        # a mesh inherited from continuation can be bloated where roundoff then limits
        # the residual; start the ladder from the fresh clustered mesh instead
        x = s if i == 0 else None
        sol_new = _run(prob_new, *_transfer(sol, prob, prob_new, x), t, max_nodes)
        log.append(("tol", t, d, _ok(sol_new)))
        if not _ok(sol_new):
            return prob, sol, False, tol_met
        prob, sol, tol_met = prob_new, sol_new, t
    return prob, sol, True, tol_met


def _solve_relaxed(contact, a, d, G, tol, n_nodes, max_nodes, log, k=1.0):
    """Pipkin's relaxed law: the taut solution (loose) locates the compressive zones; the
    multipoint problem (:class:`_Segmented`) with those zones wrinkled is solved from it
    and re-segmented until the zones agree with the sign of the taut hoop tension, then
    tightened to ``tol``. Where the taut solution is nowhere compressive it is the relaxed
    one (the laws agree there) and is returned as it is (tightened like the taut one)."""
    s = _mesh(n_nodes)
    tol_loose = max(tol, 1e-6)
    prob, sol, ok, tol_met = _solve_nd(contact, a, d, G, tol_loose, n_nodes, max_nodes, log, k)
    if not ok:
        return prob, sol, False, tol_met
    laws, B = _zones(prob, sol)
    if laws == (False,):
        if tol_loose != tol:
            prob, sol, ok, tol_met = _tighten(prob, sol, s, tol_loose, tol, max_nodes, log)
        laws, B = _zones(prob, sol)
        if laws == (False,):
            relaxed = _Problem(contact, a, d, G, prob.scale[:, 0], prob.SP, k, "relaxed")
            return relaxed, sol, ok, tol_met
        tol_loose = tol_met  # compressive after tightening: segment from here
    for _ in range(6):
        ref = prob.rescaled(sol)
        scale = ref.scale5[:, 0] if isinstance(ref, _Segmented) else ref.scale[:, 0]
        seg = _Segmented(contact, a, d, G, laws, scale, ref.SP, k)
        sol_seg = _run(seg, s, *seg.guess_from(prob, sol, B, s), tol_loose, max_nodes)
        log.append(("relaxed", len(laws), d, _ok(sol_seg)))
        if not _ok(sol_seg):
            return prob, sol, False, None
        prob, sol = seg, sol_seg
        laws_new, B_new = _zones(prob, sol)
        if laws_new == laws:
            break
        laws, B = laws_new, B_new
    else:
        return prob, sol, False, None
    if tol_loose == tol:
        return prob, sol, True, tol
    return _tighten(prob, sol, s, tol_loose, tol, max_nodes, log)


def reference_solve(
    E,
    h0,
    depth,
    contact="stick",
    a=5.5e-3,
    Re=0.05,
    rho=1000.0,
    g=9.81,
    tol=1e-10,
    n_nodes=401,
    max_nodes=100000,
    prestretch=1.0,
    wrinkling="taut",
) -> dict:
    """Solve the indentation problem with scipy's solve_bvp (independent reference).

    **Arguments:** ``E`` Young's modulus (Pa), ``h0`` thickness (m), ``depth`` indentation
    depth ``d > 0`` (m), ``contact`` one of ``"stick"``, ``"slip"``, ``"rounded"``,
    ``a`` punch radius (m), ``Re`` membrane radius (m), ``rho`` liquid density (kg/m^3),
    ``g`` gravity (m/s^2), ``tol`` solve_bvp tolerance (on the scaled collocation
    residual), ``n_nodes`` initial mesh size, ``max_nodes`` mesh cap, ``prestretch``
    equibiaxial pre-stretch ``lam_pre >= 1`` of the membrane before clamping (``E`` and
    ``h0`` are those of the stress-free membrane; 1: none), ``wrinkling`` ``"taut"`` (the
    neo-Hookean law as it is, compressive hoop tension allowed) or ``"relaxed"`` (Pipkin's
    tension-field law: where the taut hoop tension would be negative the membrane is
    wrinkled, ``T_phi = 0`` and ``T_s = L_s^(3/2) - L_s^(-3/2)``).

    **Returns:** dict with ``force``, ``force_membrane``, ``force_pressure`` (N),
    ``pressure`` (P0, Pa), ``R0`` (m), ``lam_s0``, ``lam_phi0``, ``alpha0`` (at R0+;
    the stretches relative to the pre-stretched state),
    ``success`` (solve_bvp status 0 at the requested ``tol`` and no fold), ``folded``
    (``|alpha| >= pi/2`` somewhere: outside the model), ``tol_met`` (tightest tolerance
    at which solve_bvp converged; when tightening to ``tol`` fails, the numbers are
    those of that looser solution and ``success`` is False), ``bvp`` (scipy result),
    ``log`` (continuation steps), ``wrinkling``, ``hoop_violation`` (relaxed: largest
    taut hoop tension of the wrong sign for the law used at a node, relative to max
    ``|T_s|``; ~0 when the zones are consistent), ``switch_R`` (m: the radii where the
    taut hoop tension of the solution changes sign, i.e. the ends of the wrinkled zones
    under the relaxed law, of the compressive zones under the taut one),
    ``wrinkled_at_edge`` (taut hoop tension < 0 at ``Re``), and the scales needed by
    :func:`reference_profile`.
    """
    if contact not in _CONTACTS:
        raise ValueError(f"contact must be one of {_CONTACTS}, got {contact!r}")
    if not depth > 0:
        raise ValueError(f"depth must be > 0, got {depth!r}")
    if not (np.isfinite(prestretch) and prestretch >= 1.0):
        raise ValueError(f"prestretch must be a finite number >= 1, got {prestretch!r}")
    if wrinkling not in _WRINKLING:
        raise ValueError(f"wrinkling must be one of {_WRINKLING}, got {wrinkling!r}")
    k = float(prestretch)
    C = E * h0 / 3.0
    a_nd = a / Re
    d_nd = depth / Re
    G = rho * g * Re**2 / C
    log: list = []
    if wrinkling == "relaxed":
        prob, sol, converged, tol_met = _solve_relaxed(
            contact, a_nd, d_nd, G, tol, n_nodes, max_nodes, log, k
        )
    else:
        prob, sol, converged, tol_met = _solve_nd(
            contact, a_nd, d_nd, G, tol, n_nodes, max_nodes, log, k
        )

    out = dict(
        success=False, folded=False, bvp=sol, log=log, contact=contact, tol_met=tol_met,
        C=C, Re=Re, a=a, depth=depth, G=G, rho=rho, g=g, prestretch=k, _problem=prob,
        wrinkling=wrinkling,
    )
    nan = float("nan")
    if sol is None:
        out.update(force=nan, force_membrane=nan, force_pressure=nan, pressure=nan,
                   R0=nan, lam_s0=nan, lam_phi0=nan, alpha0=nan,
                   switch_R=np.array([]), wrinkled_at_edge=False)
        return out
    y0 = sol.y[:, 0] * prob.scale[:, 0]
    es0, ep0, alpha0 = y0[0], y0[1], y0[2]
    P0 = sol.p[0] * prob.SP
    R0 = prob.R0(sol.p)
    T_s0, _ = _tensions(es0, ep0, prob.k, prob.relaxed)
    Fm = 2.0 * np.pi * a_nd * T_s0 * np.sin(alpha0)
    Fp = np.pi * a_nd**2 * (P0 + G * d_nd)
    alpha_all = prob.nodes(sol)[1][2]
    folded = bool(np.max(np.abs(alpha_all)) >= np.pi / 2)
    out.update(
        force=float((Fm + Fp) * C * Re),
        force_membrane=float(Fm * C * Re),
        force_pressure=float(Fp * C * Re),
        pressure=float(P0 * C / Re),
        R0=float(R0 * Re),
        lam_s0=float(1.0 + es0),
        lam_phi0=float(1.0 + ep0),
        alpha0=float(alpha0),
        folded=folded,
        success=bool(converged and sol.status == 0 and not folded),
    )
    if isinstance(prob, _Segmented):
        R_sw = prob.bounds(sol.p)[1:-1]
        edge_wrinkled = prob.laws[-1]
    else:
        switch_s, edge_hoop = _hoop_sign_changes(prob, sol)
        R_sw = R0 + (1.0 - R0) * switch_s
        edge_wrinkled = bool(edge_hoop < 0.0)
    violation = _hoop_violation(prob, sol) if prob.relaxed else 0.0
    out.update(switch_R=R_sw * Re, wrinkled_at_edge=edge_wrinkled, hoop_violation=violation)
    return out


def _hoop_sign_changes(prob, sol):
    """Sign changes of the taut hoop tension along the solution (s in [0, 1]): bracketed
    between the mesh nodes, then located on solve_bvp's interpolant. Returns the switch
    points ``s`` and the taut hoop tension at ``s = 1``."""

    def hoop(x):
        y = sol.sol(x) * prob.scale[:, 0] if np.ndim(x) == 0 else sol.sol(x) * prob.scale
        return _taut_tensions(y[0], y[1], prob.k)[1]

    x = sol.x
    y = sol.y * prob.scale
    T = _taut_tensions(y[0], y[1], prob.k)[1]
    roots = []
    for i in np.nonzero(np.sign(T[:-1]) * np.sign(T[1:]) < 0)[0]:
        try:
            roots.append(brentq(hoop, x[i], x[i + 1], xtol=1e-15, rtol=4 * np.finfo(float).eps))
        except ValueError:  # no sign change on the interpolant: take the linear root
            roots.append(x[i] - T[i] * (x[i + 1] - x[i]) / (T[i + 1] - T[i]))
    return np.array(roots), float(T[-1])


def reference_profile(result: dict, R):
    """Profiles at dimensional material radius ``R`` (m), from solve_bvp's interpolant.

    **Arguments:** ``result`` from :func:`reference_solve`; ``R`` array of material radii
    in ``[0, Re]`` (m), measured in the pre-stretched flat state. Under the punch
    (``R < R0``) the flat, equibiaxial state is returned (stick: ``lam = 1``;
    slip/rounded: ``lam = a/R0``), with ``alpha = 0``. The stretches are relative to the
    pre-stretched state (total stretches: ``prestretch`` times these); the tensions are
    those of the total stretches.

    **Returns:** dict with ``lam_s``, ``lam_phi``, ``alpha`` (rad), ``z`` (m), ``r`` (m),
    ``T_s``, ``T_phi`` (N/m) of the solution's law (``result["wrinkling"]``), and
    ``wrinkled`` (bool: the taut hoop tension is negative; under the relaxed law the
    tensions there are the wrinkled ones).
    """
    sol = result["bvp"]
    prob = result["_problem"]
    Re = result["Re"]
    C = result["C"]
    R_nd = np.atleast_1d(np.asarray(R, dtype=float)) / Re
    R0 = prob.R0(sol.p)
    y = prob.states(sol, R_nd)
    es, ep, alpha, z = y[0], y[1], y[2], y[3]
    under = R_nd < R0
    lam_under = prob.a / R0
    es = np.where(under, lam_under - 1.0, es)
    ep = np.where(under, lam_under - 1.0, ep)
    alpha = np.where(under, 0.0, alpha)
    z = np.where(under, -prob.d, z)
    T_s, T_phi = _tensions(es, ep, prob.k, prob.relaxed)
    return dict(
        lam_s=1.0 + es, lam_phi=1.0 + ep, alpha=alpha, z=z * Re,
        r=R_nd * (1.0 + ep) * Re, T_s=T_s * C, T_phi=T_phi * C,
        wrinkled=_wrinkled(es, ep, prob.k),
    )


def first_integral(result: dict, at_nodes: bool = True):
    """Nondimensional Q(R) = 2 pi r T_s sin(alpha) + pi p r^2 at the mesh nodes (``T_s``
    of the solution's law, taut or relaxed).

    **Returns:** ``(R, Q)`` nondimensional (R by Re, Q by C Re).
    """
    sol = result["bvp"]
    prob = result["_problem"]
    R, y = prob.nodes(sol)
    es, ep, alpha, z = y[0], y[1], y[2], y[3]
    P0 = sol.p[0] * prob.SP
    r = R * (1.0 + ep)
    T_s, _ = _tensions(es, ep, prob.k, prob.relaxed)
    Q = 2 * np.pi * r * T_s * np.sin(alpha) + np.pi * (P0 - prob.G * z) * r**2
    return R, Q
