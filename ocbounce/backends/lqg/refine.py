"""Sub-grid refinement of the impact time: bounded Brent, then a polish on a fixed stencil."""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
from numpy.typing import NDArray

from ocbounce.statement.problem import CycleProblem

_GOLDEN = 0.5 * (3.0 - math.sqrt(5.0))

POLISH_HALF_WIDTH = 3e-5
"""Half-width (s) of the stencil of :func:`_polish`. The cost is far from parabolic on this
scale (the vertex of a least-squares parabola moves by 1e-8 s from a half-width of 1e-6 s to
3e-5 s on g1..g7), but the local minimum of a least-squares cubic agrees to 5e-12 s for
half-widths from 1e-6 to 1e-4 s; at 3e-5 s the rounding noise of the cost (4e-14 relative)
moves it by less than 1e-11 s."""

POLISH_POINTS = 9
"""Points of the stencil of :func:`_polish` (odd, symmetric about its centre)."""


def _bounded_brent(f: Callable[[float], float], a: float, b: float, xatol: float) -> float:
    """Brent's minimization (golden section with parabolic steps) of ``f`` on ``[a, b]``.

    The termination rule is that of Brent (1973) with ``tol = 1.5e-8 |x| + xatol / 3``, so the
    minimizer is located to about ``xatol``; the result is the best point evaluated.
    """
    sqrt_eps = math.sqrt(2.2e-16)
    v = w = x = a + _GOLDEN * (b - a)
    fv = fw = fx = f(x)
    d = e = 0.0
    for _ in range(500):
        xm = 0.5 * (a + b)
        tol1 = sqrt_eps * abs(x) + xatol / 3.0
        tol2 = 2.0 * tol1
        if abs(x - xm) <= tol2 - 0.5 * (b - a):
            break
        golden = True
        if abs(e) > tol1:  # try a parabola through x, w, v
            r = (x - w) * (fx - fv)
            q = (x - v) * (fx - fw)
            p = (x - v) * q - (x - w) * r
            q = 2.0 * (q - r)
            if q > 0.0:
                p = -p
            q = abs(q)
            e_prev, e = e, d
            if abs(p) < abs(0.5 * q * e_prev) and q * (a - x) < p < q * (b - x):
                d = p / q
                u = x + d
                if u - a < tol2 or b - u < tol2:
                    d = tol1 if xm >= x else -tol1
                golden = False
        if golden:
            e = (a - x) if x >= xm else (b - x)
            d = _GOLDEN * e
        u = x + (d if abs(d) >= tol1 else math.copysign(tol1, d if d != 0 else 1.0))
        fu = f(u)
        if fu <= fx:
            if u >= x:
                a = x
            else:
                b = x
            v, fv, w, fw, x, fx = w, fw, x, fx, u, fu
        else:
            if u < x:
                a = u
            else:
                b = u
            if fu <= fw or w == x:
                v, fv, w, fw = w, fw, u, fu
            elif fu <= fv or v == x or v == w:
                v, fv = u, fu
    return x


def _cubic_minimum(s: NDArray, f: NDArray) -> float | None:
    """The local minimum, in ``s`` units, of the least-squares cubic through ``(s, f)`` on a
    stencil symmetric about 0 (``None`` if the fit has none)."""
    s2 = s * s
    m0, m2, m4, m6 = float(s.size), float(s2.sum()), float((s2 * s2).sum()), float(
        (s2 * s2 * s2).sum())
    even0, even2 = float(f.sum()), float(s2 @ f)
    odd1, odd3 = float(s @ f), float((s2 * s) @ f)
    p2 = (m0 * even2 - m2 * even0) / (m0 * m4 - m2 * m2)
    det = m2 * m6 - m4 * m4
    p1 = (m6 * odd1 - m4 * odd3) / det
    p3 = (m2 * odd3 - m4 * odd1) / det
    D = p2 * p2 - 3.0 * p1 * p3  # f' = p1 + 2 p2 s + 3 p3 s^2 = 0
    if not (D >= 0.0 and p2 > 0.0):
        return None
    return -p1 / (p2 + math.sqrt(D))


def _polish(cost: Callable[[NDArray], NDArray], x: float, a: float, b: float,
            kink: float) -> float:
    """The local minimum of a least-squares cubic through the cost on a symmetric stencil
    about ``x`` (:data:`POLISH_POINTS` points over ``+- POLISH_HALF_WIDTH``), recentred once.

    Brent's method compares costs that differ by less than their rounding noise near the
    minimum (4e-14 relative), so its answer wanders by ~1e-8 s between implementations; the
    minimum of a fit over a stencil averages the noise out and is reproducible to ~1e-11 s.
    The stencil stays on one side of the grid time ``kink`` (where the cost, smooth in the
    partial step between grid times, may have a kink) and inside ``[a, b]``. Returns ``x`` when
    the fit has no minimum or it leaves the neighbourhood of ``x``.
    """
    lo, hi = (a, kink) if x < kink else (kink, b)
    if not lo < hi:
        lo, hi = a, b
    w = POLISH_HALF_WIDTH
    if hi - lo < 4 * w:
        return x
    K = POLISH_POINTS // 2
    s = np.arange(-K, K + 1) / K
    c = x
    for _ in range(2):
        c = min(max(c, lo + w), hi - w)
        f = cost(c + w * s)
        if not np.all(np.isfinite(f)):
            return x
        v = _cubic_minimum(s, f - f[K])
        if v is None:
            return x
        v = min(max(c + w * v, lo), hi)
        if abs(v - c) <= w:
            return v if abs(v - x) <= 4 * w else x
        c = v
    return x


def _target_function(problem: CycleProblem, T_check: float
                     ) -> Callable[[float], tuple[float, float]]:
    """``T -> (r_des, r_dot_des)`` of Eqs 1 and 6 in scalar arithmetic (the operations of
    :func:`ocbounce.statement.ball.impact_target`, without its array checks), checked against
    :meth:`CycleProblem.target_at` at ``T_check``; that method itself if they differ."""
    p = problem.parameters
    b0, v0, g = p["ball_position"], p["ball_velocity"], p["gravity"]
    alpha, apex = p["restitution"], p["target_apex"]

    def fast(T: float) -> tuple[float, float]:
        b = b0 + v0 * T - 0.5 * g * T * T
        r_dot = (alpha * (v0 - g * T) + math.sqrt(2.0 * g * (apex - min(b, apex)))) / (
            1.0 + alpha)
        return b, r_dot

    def slow(T: float) -> tuple[float, float]:
        tg = problem.target_at(T)
        return float(tg[0]), float(tg[1])

    ref = slow(T_check)
    got = fast(T_check)
    same = all(abs(x - y) <= 4e-16 * max(abs(y), 1.0) for x, y in zip(got, ref, strict=True))
    return fast if same else slow
