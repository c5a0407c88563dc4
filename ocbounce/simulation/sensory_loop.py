r"""The brain's estimator in the simulated trial: a delay-compensated Kalman filter, compiled.

The plant runs on the control grid as in :mod:`ocbounce.simulation.cycle` (ZOH steps of the impact
phase, then of the free phase, and at each impact a partial step to the contact instant). The
controller knows the step matrices and its own commands ``u`` and receives, at every sample
``t`` (the step starts, and the impact instant), the delayed observation of the sensory
channel (:class:`ocbounce.statement.sensing.ObservationModel`)

.. math::
    y_t = H x_{t-d} + \omega_t + \textstyle\sum_j s_j (H x_{t-d})_j\,\epsilon^j_t,

``d`` the delay in samples (:func:`ocbounce.statement.sensing.delay_steps`). It keeps

* a Kalman filter of the **delayed** state, :math:`m_t = E[x_{t-d} \mid y_0..y_t]` with
  covariance :math:`P_t`: the update with :math:`y_t` (gain
  :math:`K = P H^\top S^{-}`, :math:`S = H P H^\top + \Omega^\omega + \mathrm{diag}(s_j^2
  E[(Hx)_j^2])` with the second moment from the prior, Todorov's 2005 treatment of the
  state-dependent noise, and :math:`S^-` a generalized inverse that drops directions of zero
  variance); the time update through the oldest step of the window, with the process noise of
  the signal-dependent motor noise at the command actually applied, :math:`\kappa u^2 B
  B^\top` (Eq 10);
* the **prediction** of the current state through the last ``d`` steps, which it stored with
  its commands: :math:`\hat x_t = \Phi m_t + \sum_{s} (\prod A)(B_s u_s + a_s)`, :math:`\Phi`
  the product of the window's ``A`` (:math:`A_\text{free}^d`, precomputed, when the window
  holds free-phase steps only). It is kept recursively:
  :math:`\hat x_{t+1} = A_t \hat x_t + B_t u_t + a_t` after the step and
  :math:`\hat x_t \leftarrow \hat x_t + \Phi(K\nu_t + \eta_t)` after the update, which is
  :math:`\Phi m_t + \dots` again (the same conditional mean as a Kalman filter on the
  delay-augmented state of :func:`ocbounce.statement.sensing.delay_augmented_system`, whose first
  block
  it is; ``tests/test_sensory_loop.py`` compares them step by step);
* the **internal estimation noise** :math:`\eta_t \sim N(0, \Omega^\eta)` on the estimate
  of the current state after each update, as :mod:`ocbounce.numerics.estimation` states it (Todorov
  2005: on the estimate of :math:`x_t` only): :math:`\hat x_t \leftarrow \hat x_t +
  \eta_t`. Without delay that is :math:`m \leftarrow m + \eta_t`, :math:`P \leftarrow P +
  \Omega^\eta`. With a delay, :math:`\eta_t` is also added to the affine term of the
  window's newest step (the step into :math:`x_t`), which is the same as adding it to the
  estimate of :math:`x_t`: the delayed filter receives it, and :math:`P` its covariance
  :math:`\Omega^\eta`, when that step leaves the window ``d`` samples later (a flag per
  slot), the estimate of the delayed state being untouched before.

Before the first sample the plant is taken at rest at its initial state (the augmented
system's default history): the window starts with ``d`` identity steps.

The control is certainty-equivalent: :math:`u_t = -L_t [\hat x_t;\ \text{target};\ 1]` with
the gains of the fully observed law (Eqs 10-11). ``ocbounce.numerics.estimation`` computes the
optimal
law for the estimator instead; ``benchmarks/bench_sensory_loop.py`` prints the expected cost
of both.

Every dimension comes from the array shapes: the plant state has ``n = A.shape[0]`` entries,
the step matrices are the ``(n, n_z)`` plant rows of the grid's augmented step (``z = [x,
target, 1]``, the affine part in the last column), ``B`` is ``(n,)``, the gains ``(n_z,)``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numba.extending import intrinsic
from numpy.typing import NDArray

from ocbounce.errors import ProblemError
from ocbounce.numerics.jit import kernel
from ocbounce.numerics.lq_kernels import norm_1
from ocbounce.statement.sensing import ObservationModel, delay_steps

__all__ = ["SensoryLoop", "sensory_loop", "estimator_arrays", "observe_update", "push_step",
           "push_partial", "current_error_cov", "estimator_step", "borrow", "borrowed"]

PIVOT_TOLERANCE = 1e-13
"""Relative size of an innovation-covariance pivot under which the direction is taken to carry
no variance (dropped from the generalized inverse)."""


# --------------------------------------------------------------------------------------------
# Compiled kernels. The estimator's state is the tuple
#   est = (m (n,), P (n, n), xh (n,), WA (d, n, n), Wc (d, n), Wg (d, n), Wfree (d,), iw (3,),
#          Weta (d,))
# with iw = [head (oldest slot of the window), non-free slots in it, head of the true ring] and
# Weta[h] = 1 when the internal estimation noise of a sample was added to slot h's affine term
# (its covariance then enters P when the slot leaves the window);
# the channel's constants and the true state's ring are
#   chan = (H (k, n), sd (k,), sdep (k,), esd (n,), Phi_free (n, n), Xr (d, n), flags (3,),
#           y (k,), work)
# with flags = [has state-dependent noise, has estimation noise, has additive noise] and
# work = (PH (n, k), S (k, k), Sw (k, k), Lf (k, k), K (n, k), tk (k,), nu (k,), dm (n,),
#         out (n,), tn (n,), AP (n, n), order (k,), used (k,), c (n,), gv (n,)) scratch arrays.
#
# The step's kernels (``_k_*``, inlined) take the arrays themselves and the sizes ``n``
# (states) and ``k`` (outputs); the entry points of one step (observe_update, update,
# push_step) and the cycle's step (estimator_step) call them. The cycle of
# :func:`ocbounce.simulation.cycle.cycle` binds the arrays once per cycle as views that hold
# no references (borrowed) and passes the racket's literal sizes, so that the small loops
# unroll.
# --------------------------------------------------------------------------------------------


@kernel(inline=True)
def _k_apply_window(WA, iw, Phi, v, out, tn, n):  # pragma: no cover - compiled
    """``out = Phi v``: the product of the window's ``A`` (oldest first), or ``A_free^d``
    when the window holds free-phase steps only."""
    d = WA.shape[0]
    if iw[1] == 0:
        for r in range(n):
            acc = 0.0
            for c in range(n):
                acc += Phi[r, c] * v[c]
            out[r] = acc
    else:
        for r in range(n):
            out[r] = v[r]
        for j in range(d):
            h = (iw[0] + j) % d
            for r in range(n):
                acc = 0.0
                for c in range(n):
                    acc += WA[h, r, c] * out[c]
                tn[r] = acc
            for r in range(n):
                out[r] = tn[r]


@kernel(inline=True)
def _k_observe(rng, H, sd, sdep, flags, Xr, iw, x_now, y, n, k):  # pragma: no cover
    """``y = H x_{t-d} + omega + sum_j s_j (H x_{t-d})_j eps_j`` (the oldest sample of the
    true state's ring, or ``x_now`` without delay)."""
    d = Xr.shape[0]
    hr = iw[2]
    for j in range(k):
        acc = 0.0
        for c in range(n):
            acc += H[j, c] * (Xr[hr, c] if d > 0 else x_now[c])
        hx = acc
        if flags[2]:
            acc += sd[j] * rng.standard_normal()
        if flags[0]:
            acc += sdep[j] * hx * rng.standard_normal()
        y[j] = acc


@kernel(inline=True)
def _k_gain(S, PH, K, Sw, Lf, order, used, tk, n, k):  # pragma: no cover - compiled
    """``K = P H' S^-`` (``n x k``): the outputs of the largest Schur pivots of ``S`` are kept
    until the rest carry (numerically) no variance of their own; the others are combinations
    of these and get no gain (the conditional mean, whatever generalized inverse is used).
    Closed forms for one and two outputs, a pivoted Cholesky factorization otherwise."""
    if k == 1:
        s = S[0, 0]
        for r in range(n):
            K[r, 0] = PH[r, 0] / s if s > 0.0 else 0.0
    elif k == 2:
        p = 0 if S[0, 0] >= S[1, 1] else 1
        q = 1 - p
        d0 = S[p, p]
        d1 = S[q, q] - S[q, p] * S[q, p] / d0 if d0 > 0.0 else 0.0
        if d0 > 0.0 and d1 > PIVOT_TOLERANCE * d0:
            det = d0 * d1
            i00, i11, i01 = S[1, 1] / det, S[0, 0] / det, -S[0, 1] / det
            for r in range(n):
                a, b = PH[r, 0], PH[r, 1]
                K[r, 0] = a * i00 + b * i01
                K[r, 1] = a * i01 + b * i11
        else:
            for r in range(n):
                K[r, p] = PH[r, p] / d0 if d0 > 0.0 else 0.0
                K[r, q] = 0.0
    else:
        _gain_general(S, PH, K, Sw, Lf, order, used, tk)


@kernel
def _gain_general(S, PH, K, Sw, Lf, order, used, tk):  # pragma: no cover - compiled
    """:func:`_k_gain` for three or more outputs: a pivoted Cholesky factorization of ``S``."""
    n, k = PH.shape
    smax = 0.0
    for i in range(k):
        smax = max(smax, S[i, i])
        used[i] = 0
        for j in range(k):
            Sw[i, j] = S[i, j]
            Lf[i, j] = 0.0
    rank = 0
    for j in range(k):
        p, best = -1, 0.0
        for i in range(k):
            if used[i] == 0 and Sw[i, i] > best:
                p, best = i, Sw[i, i]
        if p >= 0 and best > PIVOT_TOLERANCE * smax and rank == j:
            used[p] = 1
            order[j] = p
            dp = np.sqrt(best)
            for i in range(k):
                Lf[i, j] = Sw[i, p] / dp if used[i] == 0 else 0.0
            Lf[p, j] = dp
            for i in range(k):
                if used[i] == 0:
                    for q in range(k):
                        if used[q] == 0:
                            Sw[i, q] -= Lf[i, j] * Lf[q, j]
            rank += 1
    for r in range(n):  # row r of K: S_II^{-1} (P H')[r, I], zero off I
        for j in range(k):
            K[r, j] = 0.0
        for j in range(rank):  # forward: Lf[I] is lower triangular in the pivot order
            p = order[j]
            acc = PH[r, p]
            for q in range(j):
                acc -= Lf[p, q] * tk[q]
            tk[j] = acc / Lf[p, j]
        for j in range(rank - 1, -1, -1):  # backward with Lf[I]'
            acc = tk[j]
            for q in range(j + 1, rank):
                acc -= Lf[order[q], j] * tk[q]
            tk[j] = acc / Lf[order[j], j]
        for j in range(rank):
            K[r, order[j]] = tk[j]


@kernel(inline=True)
def _k_update(rng, m, P, xh, WA, Wc, Weta, iw, H, sd, sdep, esd, Phi, flags, y, PH, S, Sw, Lf,
              K, tk, nu, dm, out, tn, order, used, n, k):  # pragma: no cover - compiled
    """The measurement update of the delayed filter with ``y``, the same correction carried to
    the current estimate through the window, and the internal estimation noise on the current
    estimate (with a delay: also on the affine term of the window's newest slot, so that the
    delayed estimate receives it when that slot leaves the window)."""
    d = WA.shape[0]
    for r in range(n):  # P H'
        for j in range(k):
            acc = 0.0
            for c in range(n):
                acc += P[r, c] * H[j, c]
            PH[r, j] = acc
    for i in range(k):  # S = H P H' + R (+ the state-dependent noise's variance)
        hm = 0.0
        for c in range(n):
            hm += H[i, c] * m[c]
        nu[i] = y[i] - hm
        for j in range(k):
            acc = 0.0
            for c in range(n):
                acc += H[i, c] * PH[c, j]
            S[i, j] = acc
        if flags[0]:
            S[i, i] += sdep[i] * sdep[i] * (hm * hm + S[i, i])
        S[i, i] += sd[i] * sd[i]
    _k_gain(S, PH, K, Sw, Lf, order, used, tk, n, k)
    for r in range(n):
        acc = 0.0
        for j in range(k):
            acc += K[r, j] * nu[j]
        dm[r] = acc
    for r in range(n):  # P <- P - K (P H')', symmetrized
        for c in range(r, n):
            a1 = 0.0
            a2 = 0.0
            for j in range(k):
                a1 += K[r, j] * PH[c, j]
                a2 += K[c, j] * PH[r, j]
            v = 0.5 * ((P[r, c] - a1) + (P[c, r] - a2))
            P[r, c] = v
            P[c, r] = v
    if d == 0:
        if flags[1]:  # the current estimate is the delayed one
            for r in range(n):
                dm[r] += esd[r] * rng.standard_normal()
                P[r, r] += esd[r] * esd[r]
        for r in range(n):
            m[r] += dm[r]
            xh[r] = m[r]
    else:
        for r in range(n):
            m[r] += dm[r]
        _k_apply_window(WA, iw, Phi, dm, out, tn, n)
        for r in range(n):
            xh[r] += out[r]
        if flags[1]:  # eta on x_hat; into m (and its variance into P) d samples later
            h = (iw[0] + d - 1) % d
            for r in range(n):
                e = esd[r] * rng.standard_normal()
                xh[r] += e
                Wc[h, r] += e
            Weta[h] = 1


@kernel(inline=True)
def _k_affine(out, AB, ph, c, x, n):  # pragma: no cover - compiled
    """``out <- A x + c`` (``A = AB[ph]``, its first ``n`` columns)."""
    for r in range(n):
        acc = c[r]
        for q in range(n):
            acc += AB[ph, r, q] * x[q]
        out[r] = acc


@kernel(inline=True)
def _k_time_update(m, P, AB, ph, c, gv, tn, AP, n):  # pragma: no cover - compiled
    """``m <- A m + c``, ``P <- A P A' + g g'`` (``A = AB[ph]``, its first ``n`` columns)."""
    _k_affine(tn, AB, ph, c, m, n)
    for r in range(n):
        for q in range(n):
            a = 0.0
            for p in range(n):
                a += AB[ph, r, p] * P[p, q]
            AP[r, q] = a
    for r in range(n):
        m[r] = tn[r]
    for r in range(n):
        for q in range(r, n):
            a = gv[r] * gv[q]
            for p in range(n):
                a += AP[r, p] * AB[ph, q, p]
            P[r, q] = a
            P[q, r] = a


@kernel(inline=True)
def _k_time_update_slot(m, P, WA, Wc, Wg, Weta, esd, h, tn, AP, n):  # pragma: no cover
    """:func:`_k_time_update` with the step of the window's slot ``h`` (and the variance of
    the internal estimation noise its affine term carries, if any)."""
    _k_time_update(m, P, WA, h, Wc[h], Wg[h], tn, AP, n)
    if Weta[h]:
        for r in range(n):
            P[r, r] += esd[r] * esd[r]


@kernel(inline=True)
def _k_push(m, P, xh, WA, Wc, Wg, Wfree, Weta, esd, iw, Xr, tn, AP, AB, ph, c, gv, free, x_now,
            n):  # pragma: no cover - compiled
    """The step just taken (``x+ = A x + c``, ``A = AB[ph]``, motor-noise column ``g``) into
    the estimator: the oldest step of the window moves the delayed filter on, the new one
    enters the window and the current estimate; ``x_now`` enters the true state's ring."""
    d = WA.shape[0]
    if d == 0:
        _k_time_update(m, P, AB, ph, c, gv, tn, AP, n)
        for r in range(n):
            xh[r] = m[r]
    else:
        h = iw[0]
        _k_time_update_slot(m, P, WA, Wc, Wg, Weta, esd, h, tn, AP, n)
        Weta[h] = 0
        if Wfree[h] == 0:
            iw[1] -= 1
        for r in range(n):
            for q in range(n):
                WA[h, r, q] = AB[ph, r, q]
            Wc[h, r] = c[r]
            Wg[h, r] = gv[r]
        Wfree[h] = 1 if free else 0
        if not free:
            iw[1] += 1
        iw[0] = (h + 1) % d
        _k_affine(tn, AB, ph, c, xh, n)
        for r in range(n):
            xh[r] = tn[r]
        hr = iw[2]
        for r in range(n):
            Xr[hr, r] = x_now[r]
        iw[2] = (hr + 1) % d


@kernel(inline=True)
def estimator_step(rng, est, chan, AB, BB, ph, u, sqrt_kappa, x_start, x_end, n,
                   k):  # pragma: no cover - compiled
    """The step just taken, ``x_end = A x_start + a + B w`` of phase ``ph`` (``A = AB[ph]``,
    ``B = BB[ph]``) with the command ``u``, into the estimator (its motor noise
    ``sqrt_kappa |u| B``, ``x_start`` into the true state's ring), then the observation of the
    sample and the measurement update: :func:`push_step` and :func:`observe_update` for ``n``
    states and ``k`` outputs, on the arrays of :func:`borrowed` in the cycle's step loop."""
    m, P, xh, WA, Wc, Wg, Wfree, iw, Weta = est
    H, sd, sdep, esd, Phi, Xr, flags, y, wk = chan
    PH, S, Sw, Lf, K, tk, nu, dm, out, tn, AP, order, used, c, gv = wk
    one = AB.shape[2] - 1
    for r in range(n):
        c[r] = AB[ph, r, one] + BB[ph, r] * u
        gv[r] = sqrt_kappa * abs(u) * BB[ph, r]
    _k_push(m, P, xh, WA, Wc, Wg, Wfree, Weta, esd, iw, Xr, tn, AP, AB, ph, c, gv, ph == 1,
            x_start, n)
    _k_observe(rng, H, sd, sdep, flags, Xr, iw, x_end, y, n, k)
    _k_update(rng, m, P, xh, WA, Wc, Weta, iw, H, sd, sdep, esd, Phi, flags, y, PH, S, Sw, Lf,
              K, tk, nu, dm, out, tn, order, used, n, k)


@intrinsic
def borrow(typingctx, arr):  # pragma: no cover - compiled
    """A view of the array ``arr`` that holds no reference to its memory (no meminfo): binding
    it to a variable or an inlined kernel's argument costs no reference counting. Valid while
    ``arr`` lives."""

    def codegen(context, builder, sig, args):
        src = context.make_array(sig.args[0])(context, builder, args[0])
        view = context.make_array(sig.return_type)(context, builder)
        context.populate_array(view, data=src.data, shape=src.shape, strides=src.strides,
                               itemsize=src.itemsize, meminfo=None, parent=None)
        return view._getvalue()

    return arr(arr), codegen


@kernel(inline=True)
def borrowed(est, chan):  # pragma: no cover - compiled
    """``(est, chan)`` as views that hold no references (:func:`borrow`), for a loop that
    passes them to the step's kernels at every step: each array argument of an inlined kernel
    is otherwise re-bound, with its (atomic) reference counting, at every call, which cost
    several times the step's arithmetic. Valid while ``est`` and ``chan`` live (the cycle)."""
    m, P, xh, WA, Wc, Wg, Wfree, iw, Weta = est
    H, sd, sdep, esd, Phi, Xr, flags, y, wk = chan
    PH, S, Sw, Lf, K, tk, nu, dm, out, tn, AP, order, used, c, gv = wk
    work = (borrow(PH), borrow(S), borrow(Sw), borrow(Lf), borrow(K), borrow(tk),
            borrow(nu), borrow(dm), borrow(out), borrow(tn), borrow(AP), borrow(order),
            borrow(used), borrow(c), borrow(gv))
    return ((borrow(m), borrow(P), borrow(xh), borrow(WA), borrow(Wc), borrow(Wg),
             borrow(Wfree), borrow(iw), borrow(Weta)),
            (borrow(H), borrow(sd), borrow(sdep), borrow(esd), borrow(Phi), borrow(Xr),
             borrow(flags), borrow(y), work))


# Entry points of one step (the sizes from the shapes), for the trial loops and the tests


@kernel
def observe_update(rng, est, chan, x_now):  # pragma: no cover - compiled
    """Draw the observation of the sample (of the true state ``d`` samples back, or ``x_now``
    without delay), left in ``chan[7]``, and update the estimator with it."""
    H, sd, sdep, flags, Xr, y, iw = chan[0], chan[1], chan[2], chan[6], chan[5], chan[7], est[7]
    k, n = H.shape
    _k_observe(rng, H, sd, sdep, flags, Xr, iw, x_now, y, n, k)
    update(rng, est, chan, y)


@kernel
def update(rng, est, chan, y):  # pragma: no cover - compiled
    """The measurement update of the estimator with the observation ``y`` (then its internal
    estimation noise, drawn from ``rng``)."""
    m, P, xh, WA, Wc, Wg, Wfree, iw, Weta = est
    H, sd, sdep, esd, Phi, Xr, flags, _, wk = chan
    PH, S, Sw, Lf, K, tk, nu, dm, out, tn, AP, order, used, c, gv = wk
    k, n = H.shape
    _k_update(rng, m, P, xh, WA, Wc, Weta, iw, H, sd, sdep, esd, Phi, flags, y, PH, S, Sw, Lf,
              K, tk, nu, dm, out, tn, order, used, n, k)


@kernel
def push_step(est, chan, A, c, gv, free, x_now):  # pragma: no cover - compiled
    """The step just taken, ``x+ = A x + c`` with the motor-noise column ``g`` (``c = B u +
    a``, ``g = sqrt(kappa) |u| B``; ``A`` ``(n, >= n)``, its first ``n`` columns used; ``free``
    says it is a free-phase step of ``A_free``), into the estimator; ``x_now`` (the true
    state at the step's start) enters the true state's ring."""
    m, P, xh, WA, Wc, Wg, Wfree, iw, Weta = est
    esd, Xr, wk = chan[3], chan[5], chan[8]
    tn, AP = wk[9], wk[10]
    AB = np.ascontiguousarray(A).reshape((1, A.shape[0], A.shape[1]))
    _k_push(m, P, xh, WA, Wc, Wg, Wfree, Weta, esd, iw, Xr, tn, AP, AB, 0, c, gv, free, x_now,
            m.shape[0])


@kernel
def _expm(M, s):  # pragma: no cover - compiled
    """``exp(M s)`` by scaling and squaring of its Taylor series (small ``M``)."""
    n = M.shape[0]
    norm = norm_1(M)
    sq = 0
    h = s
    while norm * h > 0.25:
        h *= 0.5
        sq += 1
    E = np.eye(n)
    T = np.eye(n)
    for k in range(1, 30):
        T = _matmul_scale(T, M, h / k)
        E += T
        if np.max(np.abs(T)) <= 1e-20 * np.max(np.abs(E)):
            break
    for _ in range(sq):
        E = _matmul_scale(E, E, 1.0)
    return E


@kernel
def _matmul_scale(X, Y, a):  # pragma: no cover - compiled
    n, p = X.shape[0], Y.shape[1]
    out = np.empty((n, p))
    for r in range(n):
        for c in range(p):
            acc = 0.0
            for q in range(X.shape[1]):
                acc += X[r, q] * Y[q, c]
            out[r, c] = acc * a
    return out


@kernel
def push_partial(est, chan, M, s, u, sqrt_kappa, x_now):  # pragma: no cover - compiled
    """The partial step of ``s`` seconds to the contact instant with the held command ``u``:
    ``exp(M s)`` of the phase's generator ``M = [[A, B, a], 0]`` (``(n + 2)`` square, as
    :func:`ocbounce.simulation.driver.state_at` uses it) gives ``A(s)``, ``B(s)``, ``a(s)``."""
    n = est[0].shape[0]
    E = _expm(M, s)
    A = np.ascontiguousarray(E[:n, :n])
    c = np.empty(n)
    gv = np.empty(n)
    for r in range(n):
        c[r] = E[r, n] * u + E[r, n + 1]
        gv[r] = sqrt_kappa * abs(u) * E[r, n]
    push_step(est, chan, A, c, gv, False, x_now)


# --------------------------------------------------------------------------------------------
# Python interface
# --------------------------------------------------------------------------------------------


@dataclass(eq=False)
class SensoryLoop:
    """The estimator's state and the channel's constants, as the compiled kernels take them.

    Attributes
    ----------
    observation
        The sensory channel.
    d
        Delay in samples.
    est, chan
        The tuples of arrays of the kernels (module notes); ``est[0]`` the delayed estimate
        ``m``, ``est[1]`` its covariance ``P``, ``est[2]`` the current estimate ``x_hat``.
    """

    observation: ObservationModel
    d: int
    est: tuple
    chan: tuple

    @property
    def m(self) -> NDArray:
        return self.est[0]

    @property
    def P(self) -> NDArray:
        return self.est[1]

    @property
    def x_hat(self) -> NDArray:
        return self.est[2]

    def reset(self, x0: NDArray, P0: NDArray | None = None) -> None:
        """The plant at rest at ``x0`` before the first sample (estimate ``x0``, error
        covariance ``P0``, default 0; ``d`` identity steps in the window)."""
        x0 = np.asarray(x0, dtype=float)
        n = self.m.shape[0]
        if x0.shape != (n,) or not np.all(np.isfinite(x0)):
            raise ProblemError("x0", x0, f"must be {n} finite numbers")
        m, P, xh, WA, Wc, Wg, Wfree, iw, Weta = self.est
        m[:] = x0
        xh[:] = x0
        P[:] = 0.0 if P0 is None else np.asarray(P0, dtype=float)
        WA[:] = np.eye(n)
        Wc[:] = 0.0
        Wg[:] = 0.0
        Wfree[:] = 0
        Weta[:] = 0
        iw[:] = (0, self.d, 0)
        self.chan[5][:] = x0


def sensory_loop(observation: ObservationModel, A_free: NDArray, dt: float,
                 x0: NDArray | None = None) -> SensoryLoop:
    """The estimator of ``observation`` for a plant whose free-phase ZOH step is ``A_free``
    (``(n, n_z)`` plant rows, or ``(n, n)``), on the grid step ``dt``.

    Raises
    ------
    ProblemError
        If the channel observes another number of states than the plant has, or the delay is
        not a whole number of grid steps.
    """
    if not isinstance(observation, ObservationModel):
        raise ProblemError("observation", observation, "must be an ObservationModel")
    A_free = np.asarray(A_free, dtype=float)
    n = A_free.shape[0]
    if A_free.ndim != 2 or A_free.shape[1] < n:
        raise ProblemError("A_free", A_free.shape, "must be (n, >= n) plant rows of a step")
    if observation.n_plant != n:
        raise ProblemError("observation.H", observation.H.shape,
                           f"must observe the plant's {n} states")
    d = delay_steps(observation.delay, dt, observation.delay_parameter)
    est, chan = estimator_arrays(n, observation.n_outputs, d)
    H, sd, sdep, esd, Phi, _, flags, _, _ = chan
    H[:] = observation.H
    for dst, src in zip((sd, sdep, esd), observation._sd, strict=True):
        dst[:] = np.asarray(src, dtype=float)
    flags[:] = (bool(np.any(sdep)), bool(np.any(esd)), bool(np.any(sd)))
    Phi[:] = np.linalg.matrix_power(np.ascontiguousarray(A_free[:, :n]), d)
    loop = SensoryLoop(observation=observation, d=d, est=est, chan=chan)
    loop.reset(np.zeros(n) if x0 is None else x0)
    return loop


def estimator_arrays(n: int, k: int, d: int) -> tuple[tuple, tuple]:
    """The kernels' tuples ``(est, chan)`` (module notes) for ``n`` states, ``k`` outputs and a
    delay of ``d`` samples, all zero (no noise, ``H = 0``)."""
    est = (np.zeros(n), np.zeros((n, n)), np.zeros(n), np.zeros((d, n, n)), np.zeros((d, n)),
           np.zeros((d, n)), np.zeros(d, dtype=np.int64), np.zeros(3, dtype=np.int64),
           np.zeros(d, dtype=np.int64))
    work = (np.zeros((n, k)), np.zeros((k, k)), np.zeros((k, k)), np.zeros((k, k)),
            np.zeros((n, k)), np.zeros(k), np.zeros(k), np.zeros(n), np.zeros(n),
            np.zeros(n), np.zeros((n, n)), np.zeros(k, dtype=np.int64),
            np.zeros(k, dtype=np.int64), np.zeros(n), np.zeros(n))  # see the kernels' notes
    chan = (np.zeros((k, n)), np.zeros(k), np.zeros(k), np.zeros(n), np.zeros((n, n)),
            np.zeros((d, n)), np.zeros(3, dtype=np.bool_), np.zeros(k), work)
    return est, chan


def current_error_cov(loop: SensoryLoop) -> NDArray:
    """The covariance of the error of the current estimate the filter predicts: ``P``
    carried through the window with the motor noise of its steps (and the internal estimation
    noise its slots carry)."""
    m, P, xh, WA, Wc, Wg, Wfree, iw, Weta = loop.est
    esd = loop.chan[3]
    C = P.copy()
    d = WA.shape[0]
    for j in range(d):
        s = (int(iw[0]) + j) % d
        C = WA[s] @ C @ WA[s].T + np.outer(Wg[s], Wg[s])
        if Weta[s]:
            C += np.diag(esd * esd)
    return 0.5 * (C + C.T)
