r"""The continuous layer of one planned cycle, compiled: the racket on the control grid under a
linear plan (Eqs 10-11) until the ball meets it, fully observed or on the brain's estimates.

One kernel, :func:`cycle`, serves both trials: the fully observed trial is the trial on
estimates with the estimate equal to the state. Without an estimator (``est``, ``chan`` and
``obs_rng`` ``None``: numba prunes the estimator's branches when it compiles that case, so a
fully observed trial never compiles the estimator) the gains act on the plant state ``x``;
with one they act on the estimate :math:`\hat x` of the sensory channel's
estimator (certainty equivalence) and every sample (each step's end) updates the estimator
(:mod:`ocbounce.simulation.sensory_loop`: the step into the delayed filter and the window, the
delayed noisy observation, the measurement update). At a contact the estimator has not taken the
partial step (:func:`ocbounce.simulation.sensory_loop.push_partial` does).

The compiled trial loop (:mod:`ocbounce.simulation.loop`) and the Python reference loop
(:mod:`ocbounce.simulation.reference`, through :func:`run_cycle` and
:func:`run_cycle_on_estimates`) call the same kernel.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import NDArray

from ocbounce.numerics.jit import kernel
from ocbounce.simulation.kernels import contact, locate_contact
from ocbounce.simulation.sensory_loop import borrow, borrowed, estimator_step

__all__ = ["cycle", "plant_step", "run_cycle", "run_cycle_on_estimates"]


@kernel(inline=True)
def _command(gains, t, xs, e0, e1):  # pragma: no cover - compiled
    """``u = -L_t [x; e0; e1; 1]`` (Eq 11) on ``xs`` (the state, or its estimate); the racket's
    three states on literal indices."""
    n = xs.shape[0]
    if n == 3:
        return -(gains[t, 0] * xs[0] + gains[t, 1] * xs[1] + gains[t, 2] * xs[2]
                 + gains[t, 3] * e0 + gains[t, 4] * e1 + gains[t, 5])
    acc = gains[t, 0] * xs[0]
    for q in range(1, n):
        acc += gains[t, q] * xs[q]
    return -(acc + gains[t, n] * e0 + gains[t, n + 1] * e1 + gains[t, n + 2])


@kernel(inline=True)
def plant_step(AB, BB, ph, x, w, xn):  # pragma: no cover - compiled
    """``xn = A x + a + B w``: one ZOH step of phase ``ph`` (Eq 10) with the held input ``w``."""
    n = x.shape[0]
    one = AB.shape[2] - 1
    if n == 3:
        for r in range(3):
            xn[r] = (AB[ph, r, 0] * x[0] + AB[ph, r, 1] * x[1] + AB[ph, r, 2] * x[2]
                     + AB[ph, r, one] + BB[ph, r] * w)
        return
    for r in range(n):
        acc = AB[ph, r, 0] * x[0]
        for q in range(1, n):
            acc += AB[ph, r, q] * x[q]
        xn[r] = acc + AB[ph, r, one] + BB[ph, r] * w


@kernel
def cycle(obs_rng, est, chan, AB, BB, n_imp, gains, target, eta, eps, sqrt_kappa, x,
          ip, iv, b0, v0, g, dt, out_x, out_xh, out_u, kp, dvp):  # pragma: no cover - compiled
    """Run one planned cycle until contact or the plan's end; returns ``(k, s, w)``.

    The plant's steps are ``AB[0]``, ``BB[0]`` (impact phase, the first ``n_imp`` steps) and
    ``AB[1]``, ``BB[1]`` (free phase); ``x`` is the state (advanced in place); the motor noise
    ``eps`` and the target noise ``eta`` are the cycle's draws. ``dvp`` is added to the racket
    velocity ``x[iv]`` at the start of step ``kp`` (a push of the true plant, before the step's
    command). The impact lies in step ``k`` at ``s`` seconds after its start, with the held
    input ``w``; ``k = -1`` if the plan ended first. ``out_x``, ``out_xh`` and ``out_u`` receive
    the states at the step starts, the estimates (with an estimator; the first row also without)
    and the commands.

    The step loop takes the arrays as views that hold no references
    (:func:`ocbounce.simulation.sensory_loop.borrow`, bound once per cycle: the step's inlined
    kernels re-bind their array arguments at every call), on the sizes of the shapes. (Compiled
    variants for the racket's literal sizes, 3 states and 1 or 2 outputs, ran the cycle on
    estimates 1.6x faster but tripled the inlined cycle: the first sensory trial then compiled
    for 123 s against 78 s.)
    """
    AB, BB, gains, target, eta, eps = borrow(AB), borrow(BB), borrow(gains), borrow(target), \
        borrow(eta), borrow(eps)
    x, out_x, out_xh, out_u = borrow(x), borrow(out_x), borrow(out_xh), borrow(out_u)
    if est is None:
        return _k_cycle(obs_rng, est, chan, AB, BB, n_imp, gains, target, eta, eps, sqrt_kappa,
                        x, ip, iv, b0, v0, g, dt, out_x, out_xh, out_u, kp, dvp, x.shape[0], 0)
    e, ch = borrowed(est, chan)
    return _k_cycle(obs_rng, e, ch, AB, BB, n_imp, gains, target, eta, eps, sqrt_kappa, x, ip,
                    iv, b0, v0, g, dt, out_x, out_xh, out_u, kp, dvp, x.shape[0],
                    chan[0].shape[0])


@kernel(inline=True)
def _k_cycle(obs_rng, est, chan, AB, BB, n_imp, gains, target, eta, eps, sqrt_kappa, x, ip, iv,
             b0, v0, g, dt, out_x, out_xh, out_u, kp, dvp, n, k):  # pragma: no cover - compiled
    """The loop of :func:`cycle` for ``n`` states (``k`` outputs of the channel)."""
    xh = x if est is None else est[2]  # the state the gains act on
    for r in range(n):  # element by element: in the step loop a slice costs more than a step
        out_x[0, r] = x[r]
        out_xh[0, r] = xh[r]
    gap_old = b0 - x[ip]  # 0 right after an impact; > 0 for a re-plan during the flight
    for t in range(gains.shape[0]):
        if t == kp:
            x[iv] += dvp
            out_x[t, iv] = x[iv]
        u = _command(gains, t, xh, target[0] + eta[t, 0], target[1] + eta[t, 1])
        w = u * (1.0 + sqrt_kappa * eps[t])
        out_u[t] = u
        ph = 1 if t >= n_imp else 0
        xn = out_x[t + 1]  # the step's end, written in place (a borrowed view)
        plant_step(AB, BB, ph, x, w, xn)
        gap, hit = contact(b0, v0, g, (t + 1) * dt, xn, ip, iv, gap_old)
        if hit:
            return t, locate_contact(x, xn, ip, iv, b0, v0, g, t * dt, dt), w
        gap_old = gap
        if est is not None:  # (compiled only with an estimator)
            estimator_step(obs_rng, est, chan, AB, BB, ph, u, sqrt_kappa, x, xn, n, k)
        for r in range(n):
            x[r] = xn[r]
        if est is not None:
            for r in range(n):
                out_xh[t + 1, r] = xh[r]
    return -1, 0.0, 0.0


def run_cycle(Ai: NDArray, Bi: NDArray, Af: NDArray, Bf: NDArray, n_imp: int, gains: NDArray,
              target: NDArray, eta: NDArray, eps: NDArray, sqrt_kappa: float, x0: NDArray,
              ip: int, iv: int, b0: float, v0: float, g: float, dt: float, out_x: NDArray,
              out_u: NDArray, kp: int = -1, dvp: float = 0.0) -> tuple[int, float, float]:
    """One fully observed cycle of a linear plan: :func:`cycle` from ``x0`` (left unchanged),
    ``out_x[: k + 1]`` the plant states at the step starts, ``out_u`` the commands."""
    return _call(None, None, None, Ai, Bi, Af, Bf, n_imp, gains,
                 target, eta, eps, sqrt_kappa, x0, ip, iv, b0, v0, g, dt, out_x,
                 np.empty_like(out_x), out_u, kp, dvp)


def run_cycle_on_estimates(rng: np.random.Generator, est: tuple, chan: tuple, Ai: NDArray,
                           Bi: NDArray, Af: NDArray, Bf: NDArray, n_imp: int, gains: NDArray,
                           target: NDArray, eta: NDArray, eps: NDArray, sqrt_kappa: float,
                           x0: NDArray, ip: int, iv: int, b0: float, v0: float, g: float,
                           dt: float, out_x: NDArray, out_xh: NDArray, out_u: NDArray,
                           kp: int = -1, dvp: float = 0.0) -> tuple[int, float, float]:
    """One cycle on the estimates of the estimator ``est``/``chan``
    (:class:`ocbounce.simulation.sensory_loop.SensoryLoop`, holding the update of the cycle's
    first sample): ``u = -L [x_hat; target + eta; 1]`` and the estimator updated at every
    sample from the observation noise of ``rng``. Returns ``(k, s, w)`` as :func:`run_cycle`;
    with ``k = -1`` the estimator holds the update of the sample after the last step."""
    return _call(rng, est, chan, Ai, Bi, Af, Bf, n_imp, gains, target, eta, eps,
                 sqrt_kappa, x0, ip, iv, b0, v0, g, dt, out_x, out_xh, out_u, kp, dvp)


def _call(rng: np.random.Generator | None, est: tuple | None, chan: tuple | None, Ai: NDArray,
          Bi: NDArray, Af: NDArray, Bf: NDArray, n_imp: int, gains: NDArray, target: NDArray,
          eta: NDArray, eps: NDArray, sqrt_kappa: float, x0: NDArray, ip: int, iv: int,
          b0: float, v0: float, g: float, dt: float, out_x: NDArray, out_xh: NDArray,
          out_u: NDArray, kp: int, dvp: float) -> Any:
    AB = np.ascontiguousarray(np.stack([Ai, Af]))
    BB = np.ascontiguousarray(np.stack([Bi, Bf]))
    return cycle(rng, est, chan, AB, BB, int(n_imp),
                 np.ascontiguousarray(gains, dtype=float), np.asarray(target, dtype=float),
                 np.ascontiguousarray(eta, dtype=float), np.ascontiguousarray(eps, dtype=float),
                 float(sqrt_kappa), np.array(x0, dtype=float), int(ip), int(iv), float(b0),
                 float(v0), float(g), float(dt), out_x, out_xh, out_u, int(kp), float(dvp))
