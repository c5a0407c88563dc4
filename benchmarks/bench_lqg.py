"""Benchmark: the lqg free-time decision against the two strongest baselines, side by side.

For each gravity condition this times, interleaved in rounds (A B C D, A B C D, ...):

* ``solve``: ``ocbounce.solve(problem, "lqg")`` with the default options, from a built problem
  (the decision, the exact moments and expected cost of the chosen policy, and the solution's
  self-check of :meth:`CycleSolution.check`);
* ``decision``: the same without the self-check (``unsupported_reason`` then the backend's
  solve), i.e. everything the backend itself does;
* ``numpy``: the same single-sweep algorithm written in plain numpy, as a competent user would:
  zero-order hold by ``scipy.linalg.expm``, one backward sweep over the free phase, the impact
  phase batched over all candidate horizons, the quadratic form per horizon, argmin, Brent
  refinement (``scipy.optimize.minimize_scalar``) of the form with a partial step, then the
  same cubic polish as the package (so that both report the same refined ``T*``);
* ``per-horizon``: one Riccati recursion per candidate horizon (the paper's outer loop),
  compiled with numba, with the same refinement (each evaluation its own full recursion).

Both baselines start from the continuous-time matrices (:func:`linear_quadratic`, computed
once outside the timing) and run with BLAS on one thread (the faster setting for these small
matrices on a loaded machine; a two-thread ``expm`` of a 7x7 was measured at 16 ms). The grid
``T*`` of all four must be identical and the refined ``T*`` agree to 1e-9 s (checked).

``--before PATH`` also times ``solve`` and ``decision`` of another checkout (e.g. the previous
implementation) in a child process, one child run per round, interleaved with the rounds here.

Run:  python benchmarks/bench_lqg.py [--conditions g7,g1] [--rounds 5] [--before PATH]
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

try:
    from numba import njit
except ImportError:  # pragma: no cover - numba is a dependency
    def njit(*args, **kwargs):
        return (lambda f: f) if not (args and callable(args[0])) else args[0]

GOLDEN_TOL = 1e-7  # xatol of the Brent stage (the package's default refine_tol)
POLISH_W, POLISH_K = 3e-5, 4  # the package's stencil: 9 points over +- 30 us


# --------------------------------------------------------------------------------------------
# What every implementation shares: the problem's numbers
# --------------------------------------------------------------------------------------------


def problem_numbers(problem, dt):
    """Continuous matrices, candidate horizons and the target function of a problem."""
    from ocbounce.numerics.discretize import linear_quadratic

    m = linear_quadratic(problem)
    p = problem.parameters
    n_imp = int(round(p["impact_duration"] / dt))
    lo, hi = problem.admissible_impact_times()
    N_lo = max(int(math.ceil(lo / dt - 1e-9)), n_imp + 1)
    N_hi = int(math.floor(hi / dt + 1e-9))
    b0, v0, g = p["ball_position"], p["ball_velocity"], p["gravity"]
    alpha, apex = p["restitution"], p["target_apex"]

    def target(T):
        T = np.asarray(T, float)
        b = b0 + v0 * T - 0.5 * g * T * T
        rd = (alpha * (v0 - g * T) + np.sqrt(2.0 * g * (apex - np.minimum(b, apex)))) / (
            1.0 + alpha)
        return b, rd

    return dict(A_imp=m.A["impact"], B_imp=m.B["impact"], A_free=m.A["free"],
                B_free=m.B["free"], W=m.running_total, Wf=m.terminal_total,
                c2=m.signal_noise_gain ** 2, n_imp=n_imp, lo=lo, hi=hi,
                Ns=np.arange(N_lo, N_hi + 1), x0=problem.initial_state, target=target, dt=dt)


def split(T, dt, n_imp):
    """Impact time -> (grid steps, partial step after the impact phase)."""
    n = (T - n_imp * dt) / dt
    j = int(math.floor(n + 1e-9))
    delta = T - (n_imp + j) * dt
    if delta < 1e-12 * max(1.0, T):
        delta = 0.0
    return n_imp + j, delta


def zoh(A, B, h):
    from scipy.linalg import expm

    M = np.zeros((7, 7))
    M[:6, :6] = A
    M[:6, 6:] = B
    E = expm(M * h)
    return E[:6, :6], E[:6, 6:]


def z_of(d, T):
    T = np.atleast_1d(np.asarray(T, float))
    Z = np.empty((T.size, 6))
    Z[:, :3] = d["x0"]
    Z[:, 3], Z[:, 4] = d["target"](T)
    Z[:, 5] = 1.0
    return Z


def polish(q_vec, x, a, b, kink):
    """The package's refinement polish: local minimum of a least-squares cubic on 9 points over
    +- 30 us about x, on one side of the grid time ``kink``, recentred once."""
    lo, hi = (a, kink) if x < kink else (kink, b)
    if not lo < hi:
        lo, hi = a, b
    w = POLISH_W
    if hi - lo < 4 * w:
        return x
    s = np.arange(-POLISH_K, POLISH_K + 1) / POLISH_K
    c = x
    for _ in range(2):
        c = min(max(c, lo + w), hi - w)
        f = q_vec(c + w * s)
        coef = np.polyfit(s, f - f[POLISH_K], 3)
        roots = np.roots(np.polyder(coef))
        roots = roots[np.isreal(roots)].real
        mins = [r for r in roots if np.polyval(np.polyder(coef, 2), r) > 0]
        if not mins:
            return x
        v = min(max(c + w * min(mins, key=abs), lo), hi)
        if abs(v - c) <= w:
            return v if abs(v - x) <= 4 * w else x
        c = v
    return x


def refine(q_scalar, q_vec, Ts, k, lo, hi, dt):
    """Brent (scipy, bounded, xatol 1e-7) between the grid neighbours, then the polish."""
    from scipy.optimize import minimize_scalar

    a = max(Ts[k] - dt if k > 0 else lo, lo)
    b = min(Ts[k] + dt if k < len(Ts) - 1 else hi, hi)
    res = minimize_scalar(q_scalar, bounds=(a, b), method="bounded",
                          options={"xatol": GOLDEN_TOL})
    return polish(q_vec, float(res.x), a, b, float(Ts[k]))


# --------------------------------------------------------------------------------------------
# Baseline 1: the single sweep in plain numpy
# --------------------------------------------------------------------------------------------


def np_step(S, A, B, W, kappa):
    """One Riccati step, batched over leading axes of S."""
    Q, N, R = W[:6, :6], W[:6, 6:], W[6:, 6:]
    SA = S @ A
    H = R + (1.0 + kappa) * (B.T @ (S @ B))
    G = B.T @ SA + N.T
    S_prev = Q + A.T @ SA - np.swapaxes(G, -1, -2) @ (G / H)
    return 0.5 * (S_prev + np.swapaxes(S_prev, -1, -2))


def numpy_decision(d):
    dt, n_imp, Ns = d["dt"], d["n_imp"], d["Ns"]
    Ai, Bi = zoh(d["A_imp"], d["B_imp"], dt)
    Af, Bf = zoh(d["A_free"], d["B_free"], dt)
    W, kap = d["W"] * dt, d["c2"]
    J = int(Ns[-1]) - n_imp + 1
    S_free = np.empty((J + 1, 6, 6))
    S_free[0] = d["Wf"]
    for j in range(J):
        S_free[j + 1] = np_step(S_free[j], Af, Bf, W, kap)
    S = S_free[Ns - n_imp]
    for _ in range(n_imp):
        S = np_step(S, Ai, Bi, W, kap)
    Ts = Ns * dt
    Z = z_of(d, Ts)
    q = np.einsum("ni,nij,nj->n", Z, S, Z)
    k = int(np.argmin(q))

    def q_scalar(T):
        N, delta = split(T, dt, n_imp)
        S = S_free[N - n_imp]
        if delta > 0:
            Ad, Bd = zoh(d["A_free"], d["B_free"], delta)
            S = np_step(S, Ad, Bd, d["W"] * delta, kap * delta / dt)
        for _ in range(n_imp):
            S = np_step(S, Ai, Bi, W, kap)
        z = z_of(d, T)[0]
        return float(z @ S @ z)

    x = refine(q_scalar, lambda T: np.array([q_scalar(t) for t in T]), Ts, k, d["lo"], d["hi"],
               dt)
    return float(Ts[k]), (x if q_scalar(x) <= q[k] else float(Ts[k]))


# --------------------------------------------------------------------------------------------
# Baseline 2: one Riccati recursion per candidate horizon, compiled
# --------------------------------------------------------------------------------------------


@njit(cache=True)
def _nb_step(S, A, B, W, kappa, out):
    SA = np.zeros((6, 6))
    for i in range(6):
        for j in range(6):
            acc = 0.0
            for k in range(6):
                acc += S[i, k] * A[k, j]
            SA[i, j] = acc
    bsb = 0.0
    for i in range(6):
        sb = 0.0
        for k in range(6):
            sb += S[i, k] * B[k]
        bsb += B[i] * sb
    H = W[6, 6] + (1.0 + kappa) * bsb
    G = np.zeros(6)
    for j in range(6):
        acc = W[j, 6]
        for k in range(6):
            acc += B[k] * SA[k, j]
        G[j] = acc
    X = np.zeros((6, 6))
    for i in range(6):
        for j in range(6):
            acc = W[i, j]
            for k in range(6):
                acc += A[k, i] * SA[k, j]
            X[i, j] = acc - G[i] * G[j] / H
    for i in range(6):
        for j in range(6):
            out[i, j] = 0.5 * (X[i, j] + X[j, i])


@njit(cache=True)
def _nb_form(Wf, Ai, Bi, Af, Bf, W, kap, n_imp, n_free, Ap, Bp, Wp, kp, has_partial, z):
    S = Wf.copy()
    T = np.empty((6, 6))
    for _ in range(n_free):
        _nb_step(S, Af, Bf, W, kap, T)
        S[:, :] = T
    if has_partial:
        _nb_step(S, Ap, Bp, Wp, kp, T)
        S[:, :] = T
    for _ in range(n_imp):
        _nb_step(S, Ai, Bi, W, kap, T)
        S[:, :] = T
    acc = 0.0
    for i in range(6):
        for j in range(6):
            acc += z[i] * S[i, j] * z[j]
    return acc


@njit(cache=True)
def _nb_scan(Wf, Ai, Bi, Af, Bf, W, kap, n_imp, Ns, Z):
    out = np.empty(Ns.size)
    dummy = np.zeros((6, 6))
    for c in range(Ns.size):
        out[c] = _nb_form(Wf, Ai, Bi, Af, Bf, W, kap, n_imp, Ns[c] - n_imp, dummy, Bf,
                          W, 0.0, False, Z[c])
    return out


def per_horizon_decision(d):
    dt, n_imp, Ns = d["dt"], d["n_imp"], d["Ns"]
    Ai, Bi = zoh(d["A_imp"], d["B_imp"], dt)
    Af, Bf = zoh(d["A_free"], d["B_free"], dt)
    Ai, Bi, Af, Bf = Ai, Bi[:, 0].copy(), Af, Bf[:, 0].copy()
    W, kap, Wf = d["W"] * dt, d["c2"], d["Wf"]
    Ts = Ns * dt
    q = _nb_scan(Wf, Ai, Bi, Af, Bf, W, kap, n_imp, Ns, z_of(d, Ts))
    k = int(np.argmin(q))

    def q_scalar(T):
        N, delta = split(T, dt, n_imp)
        z = z_of(d, T)[0]
        if delta > 0:
            Ad, Bd = zoh(d["A_free"], d["B_free"], delta)
            return _nb_form(Wf, Ai, Bi, Af, Bf, W, kap, n_imp, N - n_imp, Ad, Bd[:, 0].copy(),
                            d["W"] * delta, kap * delta / dt, True, z)
        return _nb_form(Wf, Ai, Bi, Af, Bf, W, kap, n_imp, N - n_imp, Af, Bf, W, kap, False, z)

    x = refine(q_scalar, lambda T: np.array([q_scalar(t) for t in T]), Ts, k, d["lo"], d["hi"],
               dt)
    return float(Ts[k]), (x if q_scalar(x) <= q[k] else float(Ts[k]))


# --------------------------------------------------------------------------------------------
# The package
# --------------------------------------------------------------------------------------------


def package_rows(problem):
    """``solve`` and ``decision`` callables returning (grid T*, refined T*)."""
    import ocbounce
    from ocbounce.backends.lqg import LQGBackend, LQGOptions

    def solve():
        s = ocbounce.solve(problem, "lqg")
        assert s.success, s.message
        return s.grid_impact_time, s.impact_time

    def decision():
        be = LQGBackend()
        o = LQGOptions()
        assert be.refusal(problem, o) is None
        s = be._solve(problem, o, None)
        return s.grid_impact_time, s.impact_time

    return {"solve": solve, "decision": decision}


def timed(f):
    t0 = time.perf_counter()
    out = f()
    return time.perf_counter() - t0, out


def child_main(conditions, reps):
    """Times ``solve`` and ``decision`` here (for ``--before``) and prints JSON."""
    from formulations import ronsse2010 as R

    out = {}
    for cond in conditions:
        rows = package_rows(R.build(cond))
        for f in rows.values():
            f()  # warm-up
        out[cond] = {name: [timed(f)[0] for _ in range(reps)] for name, f in rows.items()}
        out[cond]["T"] = list(rows["solve"]())
    print(json.dumps(out))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--conditions", default="g7,g1")
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--reps", type=int, default=3, help="timed calls of each row per round")
    ap.add_argument("--before", default=None, help="another checkout to time as 'before'")
    ap.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args()
    conds = args.conditions.split(",")
    if args.child:
        child_main(conds, args.reps)
        return

    from threadpoolctl import threadpool_limits

    from formulations import ronsse2010 as R

    rows: dict[str, dict] = {}
    for cond in conds:
        p = R.build(cond)
        d = problem_numbers(p, 0.002)
        pk = package_rows(p)
        rows[cond] = {"solve": pk["solve"], "decision": pk["decision"],
                      "numpy": lambda d=d: numpy_decision(d),
                      "per-horizon": lambda d=d: per_horizon_decision(d)}
    times = {c: {k: [] for k in (*rows[c], "before solve", "before decision")} for c in conds}
    results: dict[str, dict] = {c: {} for c in conds}
    for c in conds:  # warm-up (numba compilation or its cache, first imports)
        for name, f in rows[c].items():
            with (threadpool_limits(1, "blas") if name in ("numpy", "per-horizon")
                  else contextlib.nullcontext()):
                results[c][name] = f()
    before_T = {}
    for _ in range(args.rounds):
        for c in conds:
            for name, f in rows[c].items():
                ctx = threadpool_limits(1, "blas") if name in ("numpy", "per-horizon") else None
                for _ in range(args.reps):
                    if ctx is None:
                        dt_, res = timed(f)
                    else:
                        with threadpool_limits(1, "blas"):
                            dt_, res = timed(f)
                    times[c][name].append(dt_)
                    results[c][name] = res
        if args.before:
            env = dict(os.environ, PYTHONPATH=str(Path(args.before).resolve()))
            out = subprocess.run([sys.executable, __file__, "--child", "--conditions",
                                  args.conditions, "--reps", str(args.reps)],
                                 capture_output=True, text=True, env=env, check=True,
                                 cwd=str(Path(args.before).resolve()))
            data = json.loads(out.stdout.strip().splitlines()[-1])
            for c in conds:
                times[c]["before solve"] += data[c]["solve"]
                times[c]["before decision"] += data[c]["decision"]
                before_T[c] = data[c]["T"]

    load = os.getloadavg()
    print(f"lqg free-time decision, medians (and minima) of {args.rounds} interleaved rounds x "
          f"{args.reps} calls; load average {load[0]:.2f} {load[1]:.2f} {load[2]:.2f} on "
          f"{os.cpu_count()} cores")
    has_before = bool(args.before)  # the before columns only when a checkout is timed
    print(f"{'cond':4s} {'path':12s}" + (f" {'before':>9s}" if has_before else "")
          + f" {'after':>9s} {'numpy':>9s} {'per-hor.':>9s} {'numpy/after':>11s} "
          f"{'per-hor./after':>14s}" + (f" {'before/after':>12s}" if has_before else ""))
    ok = True
    for c in conds:
        for stat, fn in (("median", statistics.median), ("min", min)):
            v = {k: fn(t) * 1e3 if t else float("nan") for k, t in times[c].items()}
            for path in ("decision", "solve"):
                after, before = v[path], v[f"before {path}"]
                label = path if stat == "median" else f"{path} min"
                print(f"{c:4s} {label:12s}" + (f" {before:7.1f}ms" if has_before else "")
                      + f" {after:7.1f}ms {v['numpy']:7.1f}ms "
                      f"{v['per-horizon']:7.1f}ms {v['numpy'] / after:10.1f}x "
                      f"{v['per-horizon'] / after:13.1f}x"
                      + (f" {before / after:11.1f}x" if has_before else ""))
        Tg = {k: v[0] for k, v in results[c].items()}
        Tr = {k: v[1] for k, v in results[c].items()}
        if c in before_T:
            Tg["before"], Tr["before"] = before_T[c]
        same_grid = len(set(Tg.values())) == 1
        spread = max(Tr.values()) - min(Tr.values())
        ref_spread = max(v for k, v in Tr.items() if k != "before") - min(
            v for k, v in Tr.items() if k != "before")
        ok &= same_grid and ref_spread <= 1e-9
        print(f"     grid T* {'identical' if same_grid else 'DIFFERENT'} ({Tg['solve']:.3f} s); "
              f"refined T* {Tr['solve']:.12f} s, spread {ref_spread:.1e} s over ocbounce and "
              f"both baselines" + (f", {spread:.1e} s with before" if c in before_T else ""))
    if not ok:
        raise SystemExit("the implementations disagree on T*")


if __name__ == "__main__":
    main()
