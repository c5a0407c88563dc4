r"""The compiled kernels of the simulated trial's steps: the contact of the ball (Eq 1) with
the racket and its instant inside a step, the exact plant state at that instant, and the
impact (Eq 3) written into the impacts table.

The plant state ``x`` has ``n_x`` entries (the statement's); ``ip`` and ``iv`` locate the
racket position and velocity in it. The ZOH matrices are ``(n_x, n_z)`` rows of the augmented
step (``z = [x, target, 1]``, so the affine part is the last column) and ``B`` is ``(n_x,)``.

Imports the ground floor and numerics only.
"""

from __future__ import annotations

import numpy as np

from ocbounce.numerics.jit import kernel
from ocbounce.numerics.lq_kernels import norm_1

__all__ = ["locate_contact", "contact", "state_at",
           "record_impact", "DONE", "PLAN_FAILED", "SERIES_FULL", "TABLES_SHORT",
           "TOO_MANY_REPLANS", "BAD_CONTACT"]

# Return codes of the compiled trial loop (:mod:`ocbounce.simulation.loop`)
DONE, PLAN_FAILED, SERIES_FULL, TABLES_SHORT, TOO_MANY_REPLANS, BAD_CONTACT = range(6)

@kernel
def locate_contact(x, xn, ip, iv, b0, v0, g, t0, dt):  # pragma: no cover - compiled
    """Time in the step ``[t0, t0 + dt]`` at which the ball (exact, Eq 1) meets the racket
    (cubic Hermite in position from the states at the step ends); bisection."""
    lo, hi = 0.0, dt
    for _ in range(60):
        s = 0.5 * (lo + hi)
        th = s / dt
        r = ((2 * th**3 - 3 * th**2 + 1) * x[ip] + (th**3 - 2 * th**2 + th) * dt * x[iv]
             + (-2 * th**3 + 3 * th**2) * xn[ip] + (th**3 - th**2) * dt * xn[iv])
        ts = t0 + s
        if b0 + v0 * ts - 0.5 * g * ts * ts - r > 0.0:
            lo = s
        else:
            hi = s
    return 0.5 * (lo + hi)


@kernel(inline=True)
def contact(b0, v0, g, t1, xn, ip, iv, gap_old):  # pragma: no cover - compiled
    """Gap ball - racket at ``t1`` and whether the descending ball has met the racket."""
    gap = b0 + v0 * t1 - 0.5 * g * t1 * t1 - xn[ip]
    return gap, gap <= 0.0 and gap_old > 0.0 and (v0 - g * t1) < xn[iv]


@kernel
def state_at(M, x, w, s, out):  # pragma: no cover - compiled
    """The plant state ``s`` seconds into a ZOH step from ``x`` with the held input ``w``.

    The first ``n_x`` entries of :math:`e^{Ms}[x; w; 1]` with the ``(n_x + 2)``-square
    generator ``M = [[A, B, a], [0, 0, 0]]`` of the phase (the exact ZOH state, as
    :func:`ocbounce.numerics.discretize.zoh` gives it), by its Taylor series on the vector: ``s``
    is split
    into ``m`` pieces with :math:`\\|M\\|_1 s/m \\le 1/2` and the series of each piece is summed
    until a term falls below 1e-20 of the sum (no BLAS, no matrix exponential).
    """
    n = M.shape[0]
    nx = n - 2
    m = max(1, int(np.ceil(norm_1(M) * s / 0.5)))
    h = s / m
    y = np.empty(n)
    for r in range(nx):
        y[r] = x[r]
    y[nx], y[nx + 1] = w, 1.0
    term = np.empty(n)
    nxt = np.empty(n)
    for _ in range(m):
        term[:] = y
        for k in range(1, 60):
            big = 0.0
            small = 0.0
            for r in range(n):
                acc = 0.0
                for c in range(n):
                    acc += M[r, c] * term[c]
                nxt[r] = acc * h / k
            for r in range(n):
                term[r] = nxt[r]
                y[r] += nxt[r]
                big = max(big, abs(y[r]))
                small = max(small, abs(nxt[r]))
            if not small > 1e-20 * big:
                break
    for r in range(nx):
        out[r] = y[r]




@kernel(inline=True)
def record_impact(row, n_rows, xi, iv, b, v, g, alpha, t_now, t_step, s, last_impact, kicked,
                  kick, t_plan, r_des, rd_des, apex, replans):  # pragma: no cover - compiled
    """The impact ``s`` seconds into the step starting ``t_step`` seconds into the cycle that
    started at ``t_now`` with the ball at
    ``(b, v)`` (Eq 1) and the racket state ``xi`` at the contact: the ball's velocity after it
    (Eq 3, plus the ``kick`` when ``kicked``), its apex and height error (Eq 2), written into
    the impacts-table ``row`` (its first ``12 + n_x`` columns). Returns ``(finite, t_hit,
    b_imp, v_after)``; with a non-finite racket state nothing is written."""
    t_hit = t_now + t_step + s
    tau = t_step + s
    b_imp = b + v * tau - 0.5 * g * tau * tau
    v_before = v - g * tau
    nx = xi.shape[0]
    finite = True
    for r in range(nx):
        finite = finite and np.isfinite(xi[r])
    if not finite:
        return False, t_hit, b_imp, v_before
    v_after = -alpha * v_before + (1.0 + alpha) * xi[iv]
    if kicked:
        v_after += kick
    ap = b_imp + v_after * v_after / (2.0 * g) if v_after > 0 else b_imp
    row[0], row[1], row[2], row[3] = n_rows, t_hit, t_hit - last_impact, b_imp
    row[4], row[5] = v_before, v_after
    for r in range(nx):
        row[6 + r] = xi[r]
    a = 6 + nx
    row[a], row[a + 1], row[a + 2] = t_plan, r_des, rd_des
    row[a + 3], row[a + 4], row[a + 5] = ap, ap - apex, replans
    return True, t_hit, b_imp, v_after
