"""Benchmark of the osqp backend against its strongest baselines, measured side by side.

1. ``resolve`` -- parametric re-solve of one horizon (the backend's T*) for new ball and
   initial states (new Eq 6 targets): :class:`ocbounce.backends.osqp.CycleQPSolver`
   (``update`` + ``solve`` of the same OSQP object) against a fresh backend solve with
   ``impact_time=T`` (the way before) and two warm-started cvxpy Parameter problems with OSQP
   at the same settings and objective scale: the same matrices (``quad_form`` of our ``P``,
   the strongest) and the reference least-squares model of :mod:`ocbounce.numerics.reference`. The
   data
   sets are interleaved; times are medians; the answers are compared.
2. ``search`` -- the free-time decision: ``ocbounce.solve(p, "osqp")`` against the lqg scan
   ``ocbounce.solve(p, "lqg", refine=False)``, interleaved; whole calls (setup, search and the
   solution's self-check), the backends' own setup + solve times, and the QPs and OSQP
   iterations of the search (its QP starts from the Riccati optimum: one iteration).
3. ``constrained`` -- the free-time search under "5 cm clearance until 0.1 s before impact"
   (``no_early_contact(sym, margin=0.05, end=0.1)``): the default (dual bounds, Clarabel for the
   QPs with inequality rows) and OSQP only (dual bounds); with ``--slow`` also the search before
   (OSQP, unconstrained bounds only), cut at ``--slow-time``; with ``--exhaustive`` every
   horizon with Clarabel, to confirm the optimum. T*, cost and their agreement are printed.
4. ``mpc`` -- shrinking-horizon MPC over one cycle with input noise: warm against cold
   re-solves of the same OSQP object and a fresh setup per re-solve.

A table (path, before, after, baseline, ratio) closes the run. ``--before DIR`` runs the
``search`` section of an older checkout ``DIR`` in a subprocess, before and after this one's,
for the "before" column. The machine may be shared: run nothing else heavy meanwhile.

Run:  python benchmarks/bench_osqp.py [--conditions g7,g1] [--sections resolve,search,...]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time
from typing import Any

import numpy as np

import ocbounce
from formulations import ronsse2010 as R

med = statistics.median


# --------------------------------------------------------------------------------------------
# 1. parametric re-solve
# --------------------------------------------------------------------------------------------


def _data_sets(p, n: int, seed: int = 0) -> list[tuple[float, float, np.ndarray]]:
    """Ball states near the steady state and racket states below the ball."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        bp = p["ball_position"] + 0.004 * abs(rng.standard_normal())
        bv = p["ball_velocity"] * (1 + 0.01 * abs(rng.standard_normal()))
        x0 = p.initial_state + [-0.002 * abs(rng.standard_normal()),
                                0.02 * rng.standard_normal(), 0.05 * rng.standard_normal()]
        out.append((bp, bv, x0))
    return out


def _cvxpy_same_matrices(qp, scale: float):
    """Our P, q(c) and constraint rows as a cvxpy Parameter problem (targets and x0)."""
    import cvxpy as cp
    import scipy.sparse as sp

    Pf = (qp.P + sp.triu(qp.P, 1).T).tocsc() * scale
    c2, x0 = cp.Parameter(2), cp.Parameter(3)
    v = cp.Variable(qp.q.size)
    qm = (qp.q_map * scale).tocsc()
    _, b = qp.rows["dynamics"]
    D = qp.dyn_map
    obj = 0.5 * cp.quad_form(v, cp.psd_wrap(Pf)) + (qm[:, :2] @ c2 + qm[:, 2].toarray().ravel()) @ v
    prob = cp.Problem(cp.Minimize(obj), [qp.A[:b] @ v == cp.hstack([x0, D[:, :2] @ c2 + D[:, 2]])])
    return prob, c2, x0, lambda: qp.split(v.value)[0]


def _cvxpy_reference(p, grid, N: int, scale: float):
    """The least-squares model of ocbounce.numerics.reference with the target and x0 as
    Parameters."""
    import cvxpy as cp

    from ocbounce.numerics.reference import psd_factor

    steps = grid.steps(N)
    c2, x0 = cp.Parameter(2), cp.Parameter(3)
    X, U = cp.Variable((N + 1, 3)), cp.Variable(N)
    groups: dict[int, tuple] = {}
    for t, st in enumerate(steps):
        groups.setdefault(id(st), (st, []))[1].append(t)
    obj, cons = 0, [X[0] == x0]
    for st, ts in groups.values():
        ts = np.array(ts)
        F = psd_factor(st.W)
        one = np.ones((len(ts), 1))
        Ucol = cp.reshape(U[ts], (len(ts), 1), order="C")
        cz = cp.reshape(c2 @ F[:, 3:5].T + F[:, 5], (1, F.shape[0]), order="C")
        obj += cp.sum_squares(X[ts] @ F[:, :3].T + one @ cz + Ucol @ F[:, 6:7].T)
        drift = cp.reshape(st.A[:3, 3:5] @ c2 + st.A[:3, 5], (1, 3), order="C")
        cons.append(X[ts + 1] == X[ts] @ st.A[:3, :3].T + Ucol @ st.B[:3].T + one @ drift)
    Ff = psd_factor(grid.model.terminal_total)
    obj += cp.sum_squares(Ff[:, :3] @ X[N] + Ff[:, 3:5] @ c2 + Ff[:, 5])
    return cp.Problem(cp.Minimize(scale * obj), cons), c2, x0, lambda: X.value.T


def resolve(conditions: list[str], n: int) -> dict[str, dict[str, float]]:
    from ocbounce.backends.osqp import CycleQPSolver, OSQPBackend, OSQPOptions

    print("1. parametric re-solve of one horizon (new ball and initial states -> new targets)")
    print(f"{'cond':5s} {'N':>5s} {'CycleQPSolver':>13s} {'no predict':>10s} {'fresh':>8s} "
          f"{'(own)':>7s} {'cvxpy same P':>12s} {'cvxpy ref':>9s} {'x fresh':>7s} "
          f"{'x cvxpy':>7s}  max dX vs fresh / cvxpy, OSQP it.")
    out = {}
    for cond in conditions:
        p = R.build(cond, signal_noise=0.0)
        T = ocbounce.solve(p, "osqp").impact_time
        o = OSQPOptions(ignore_noise=True)
        qs = CycleQPSolver(p, T, o)
        plain = CycleQPSolver(p, T, o, predict=False)
        N = qs.n_steps
        kw = dict(solver="OSQP", warm_start=True,
                  **{k: v for k, v in OSQPBackend.settings(o, qs.qp)[1].items() if k != "verbose"})
        models = {"same": _cvxpy_same_matrices(qs.qp, qs.scale),
                  "ref": _cvxpy_reference(p, qs.grid, N, qs.scale)}
        for prob, c2, x0, _ in models.values():  # compile (DPP) and a first solve, not timed
            c2.value, x0.value = qs.target, p.initial_state
            prob.solve(**kw)
        qs.solve()
        plain.solve()
        t = {k: [] for k in ("ours", "plain", "fresh", "fresh_own", "same", "ref")}
        its, dx_fresh, dx_cvx = [], 0.0, 0.0
        for i, (bp, bv, x0v) in enumerate(_data_sets(p, n)):
            t0 = time.perf_counter()
            qs.update(ball_position=bp, ball_velocity=bv, initial_state=x0v)
            r = qs.solve()
            t["ours"].append(time.perf_counter() - t0)
            its.append(r.iterations)
            t0 = time.perf_counter()
            plain.update(ball_position=bp, ball_velocity=bv, initial_state=x0v)
            plain.solve()
            t["plain"].append(time.perf_counter() - t0)
            target = qs.target
            for name, (prob, c2, x0, states) in models.items():
                t0 = time.perf_counter()
                c2.value, x0.value = target, x0v
                prob.solve(**kw)
                t[name].append(time.perf_counter() - t0)
                if name == "same":
                    X = states()
                    dx_cvx = max(dx_cvx, float(np.max(np.abs(r.states - X).max(axis=1)
                                                      / np.abs(X).max(axis=1))))
            if i % 4 == 0:
                q = p.with_parameters(ball_position=bp, ball_velocity=bv,
                                      racket_position=x0v[0], racket_velocity=x0v[1],
                                      racket_force=x0v[2])
                t0 = time.perf_counter()
                f = OSQPBackend().solve(q, impact_time=T)
                t["fresh"].append(time.perf_counter() - t0)
                t["fresh_own"].append(f.setup_time + f.solve_time)
                dx_fresh = max(dx_fresh, float(np.max(np.abs(r.states - f.states).max(axis=1)
                                                      / np.abs(f.states).max(axis=1))))
        m = {k: med(v) for k, v in t.items()}
        base = min(m["same"], m["ref"])
        out[cond] = {**m, "baseline": base}
        print(f"{cond:5s} {N:5d} {m['ours'] * 1e3:11.2f}ms {m['plain'] * 1e3:8.2f}ms "
              f"{m['fresh'] * 1e3:6.1f}ms {m['fresh_own'] * 1e3:5.1f}ms "
              f"{m['same'] * 1e3:10.2f}ms {m['ref'] * 1e3:7.2f}ms "
              f"{m['fresh'] / m['ours']:6.1f}x {base / m['ours']:6.1f}x  {dx_fresh:.1e} / "
              f"{dx_cvx:.1e}, {med(its):.0f}")
    print("   (x = time ratio to CycleQPSolver; dX relative to each state's peak; the fresh "
          "solve includes its self-check, (own) is its setup_time + solve_time)")
    return out


# --------------------------------------------------------------------------------------------
# 2. free-time search against the lqg scan
# --------------------------------------------------------------------------------------------


def search(conditions: list[str], repeat: int, quiet: bool = False) -> dict[str, dict[str, float]]:
    if not quiet:
        print("\n2. free-time search (unconstrained) against the lqg scan, interleaved")
        print(f"{'cond':5s} {'osqp call':>9s} {'lqg call':>8s} {'ratio':>6s} {'osqp own':>8s} "
              f"{'lqg own':>7s} {'ratio':>6s} {'QPs':>4s} {'it.':>4s}  T* equal")
    out = {}
    for cond in conditions:
        p = R.build(cond, signal_noise=0.0)
        ocbounce.solve(p, "osqp")
        ocbounce.solve(p, "lqg", refine=False)
        a, b, ao, bo = [], [], [], []
        for _ in range(repeat):
            t0 = time.perf_counter()
            s = ocbounce.solve(p, "osqp")
            a.append(time.perf_counter() - t0)
            ao.append(s.setup_time + s.solve_time)
            t0 = time.perf_counter()
            lq = ocbounce.solve(p, "lqg", refine=False)
            b.append(time.perf_counter() - t0)
            bo.append(lq.setup_time + lq.solve_time)
        m = dict(osqp=med(a), lqg=med(b), osqp_own=med(ao), lqg_own=med(bo))
        out[cond] = m
        if not quiet:
            print(f"{cond:5s} {m['osqp'] * 1e3:7.0f}ms {m['lqg'] * 1e3:6.0f}ms "
                  f"{m['osqp'] / m['lqg']:5.2f}x {m['osqp_own'] * 1e3:6.0f}ms "
                  f"{m['lqg_own'] * 1e3:5.0f}ms {m['osqp_own'] / m['lqg_own']:5.2f}x "
                  f"{s.extras['n_qp']:4d} {s.extras['total_iterations']:4d}  "
                  f"{abs(s.impact_time - lq.impact_time) < 1e-12}")
    if not quiet:
        print("   (call = ocbounce.solve with the solution's self-check; own = the backend's "
              "setup_time + solve_time; it. = OSQP iterations over the QPs)")
    return out


def search_before(before: str, conditions: list[str], repeat: int) -> dict[str, Any] | None:
    """The search section run on an older checkout, in a subprocess."""
    env = dict(os.environ, PYTHONPATH=os.path.abspath(before))
    cmd = [sys.executable, os.path.abspath(__file__), "--sections", "search", "--json",
           "--conditions", ",".join(conditions), "--repeat", str(repeat)]
    res = subprocess.run(cmd, env=env, capture_output=True, text=True, cwd=before)
    if res.returncode != 0:
        print(f"   (--before {before} failed: {res.stderr.strip().splitlines()[-1:]})")
        return None
    return json.loads(res.stdout.strip().splitlines()[-1])


# --------------------------------------------------------------------------------------------
# 3. constrained free-time search
# --------------------------------------------------------------------------------------------


def constrained(conditions: list[str], repeat: int, slow: bool, slow_time: float,
                exhaustive: bool) -> dict[str, dict[str, Any]]:
    from ocbounce.statement.problem import no_early_contact

    print("\n3. free-time search with 5 cm clearance until 0.1 s before impact")
    print(f"{'cond':5s} {'variant':34s} {'wall':>8s} {'status':>10s} {'T*':>7s} {'cost':>14s} "
          f"{'QPs':>4s} {'it/QP':>6s} {'s/QP':>6s} {'bound':>6s}  QP solvers")
    out: dict[str, dict[str, Any]] = {}
    for cond in conditions:
        p = R.build(cond, signal_noise=0.0)
        q = p.with_constraint(no_early_contact(p.symbols, margin=0.05, end=0.1))
        variants = [("default (dual bounds, Clarabel)", {}, repeat),
                    ("OSQP only, dual bounds", dict(qp_solver="osqp", max_time=600.0), 1)]
        if slow:
            variants.append(("before: OSQP, unconstrained bounds",
                             dict(qp_solver="osqp", dual_bounds=False, max_time=slow_time), 1))
        if exhaustive:
            variants.append(("every horizon, Clarabel",
                             dict(search="exhaustive", qp_solver="clarabel", max_time=900.0), 1))
        free = ocbounce.solve(p, "osqp")
        print(f"{cond:5s} (the unconstrained optimum: T* = {free.impact_time:.3f} s, cost "
              f"{free.cost:.3e}; the clearance multiplies it by the factor below)")
        res: dict[str, Any] = {}
        for name, kw, n in variants:
            walls = []
            for _ in range(n):
                t0 = time.perf_counter()
                s = ocbounce.solve(q, "osqp", **kw)
                walls.append(time.perf_counter() - t0)
            res[name] = (med(walls), s)
            ex = s.extras
            nq = max(ex.get("n_qp", 0), 1)
            per = (s.solve_time - ex.get("bound_time", 0.0)) / nq
            print(f"{cond:5s} {name:34s} {med(walls):7.2f}s {s.status.name:>10s} "
                  f"{s.impact_time:7.3f} {s.cost:14.10f} {ex.get('n_qp', 0):4d} "
                  f"{ex.get('total_iterations', 0) / nq:6.0f} {per:6.2f} "
                  f"{ex.get('bound_time', 0.0):5.2f}s  {ex.get('qp_solvers')}")
        ref = res["default (dual bounds, Clarabel)"][1]
        scan = ocbounce.solve(p, "lqg", refine=False).extras["cost_curve"]
        print(f"      cost / unconstrained cost = {ref.cost / free.cost:.0f}; horizons whose "
              f"unconstrained optimum is below the constrained T*'s cost (left open by those "
              f"bounds): {int(np.sum(scan < ref.cost))} of {scan.size}")
        if slow:
            from ocbounce.backends.osqp import OSQPBackend

            for rho in (0, 25):  # OSQP's own rho interval against the backend's 25
                s = OSQPBackend().solve(q, impact_time=ref.impact_time, qp_solver="osqp",
                                        settings={"adaptive_rho_interval": rho}, max_time=600.0)
                print(f"      one QP at T*, OSQP, adaptive_rho_interval={rho}: "
                      f"{s.extras['total_iterations']} iterations, {s.status.name}")
        for name, (_, s) in res.items():
            if s is not ref and s.success:
                print(f"      {name}: |dT*| = {abs(s.impact_time - ref.impact_time):.1e} s, "
                      f"cost rel. diff {abs(s.cost / ref.cost - 1):.1e}")
        out[cond] = {k: v[0] for k, v in res.items()} | {"_status": {
            k: v[1].status.name for k, v in res.items()}}
    return out


# --------------------------------------------------------------------------------------------
# 4. MPC
# --------------------------------------------------------------------------------------------


def mpc_run(p, T, every, warm, rng):
    from ocbounce.backends.osqp import OSQPOptions, ShrinkingHorizonMPC

    mpc = ShrinkingHorizonMPC(p, T, OSQPOptions(ignore_noise=True), resolve_every=every,
                              warm=warm)
    z = np.r_[p.initial_state, mpc.qp.c]
    for k, st in enumerate(mpc.qp.steps):
        u = mpc.control(k, z[:3])
        z = st.A @ z + st.B[:, 0] * u * (1 + 0.3 * rng.standard_normal())
    return mpc


def mpc(conditions: list[str], every: int) -> None:
    import osqp

    from ocbounce.backends.osqp import OSQPBackend, OSQPOptions

    o = OSQPOptions(ignore_noise=True)
    print(f"\n4. shrinking-horizon MPC, re-solve every {every} steps, 30 % input noise")
    print(f"{'cond':5s} {'re-solves':>9s} {'warm it':>8s} {'cold it':>8s} {'warm':>9s} "
          f"{'cold':>9s} {'fresh setup+solve':>18s}")
    for cond in conditions:
        p = R.build(cond, signal_noise=0.0)
        T = OSQPBackend().solve(p, ignore_noise=True).impact_time
        w = mpc_run(p, T, every, True, np.random.default_rng(0))
        c = mpc_run(p, T, every, False, np.random.default_rng(0))
        t0 = time.perf_counter()
        for _ in range(3):
            m = osqp.OSQP()
            scale, st = OSQPBackend.settings(o, w.qp)
            m.setup(w.qp.P * scale, w.qp.q * scale, w.qp.A, w._l, w._u, **st)
            m.solve(raise_error=False)
        fresh = (time.perf_counter() - t0) / 3
        print(f"{cond:5s} {len(w.iterations) - 1:9d} {med(w.iterations[1:]):8.0f} "
              f"{med(c.iterations[1:]):8.0f} {med(w.solve_times[1:]) * 1e3:7.2f}ms "
              f"{med(c.solve_times[1:]) * 1e3:7.2f}ms {fresh * 1e3:16.2f}ms")


# --------------------------------------------------------------------------------------------


def _fmt(t: float | None) -> str:
    if t is None:
        return "-"
    return f"{t * 1e3:.1f} ms" if t < 1 else f"{t:.2f} s"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--conditions", default="g7,g1")
    ap.add_argument("--constrained-conditions", default="g4,g1")
    ap.add_argument("--sections", default="resolve,search,constrained,mpc")
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--resolves", type=int, default=40, help="data sets per condition")
    ap.add_argument("--every", type=int, default=10)
    ap.add_argument("--before", default=None, help="an older checkout for the 'before' column")
    ap.add_argument("--slow", action="store_true", help="also the constrained search before")
    ap.add_argument("--slow-time", type=float, default=900.0)
    ap.add_argument("--exhaustive", action="store_true")
    ap.add_argument("--json", action="store_true", help="print the results as JSON (last line)")
    args = ap.parse_args()
    conds = args.conditions.split(",")
    sections = args.sections.split(",")
    if args.json:
        print(json.dumps({"search": search(conds, args.repeat, quiet=True)}))
        return
    res: dict[str, Any] = {}
    if "resolve" in sections:
        res["resolve"] = resolve(conds, args.resolves)
    if "search" in sections:
        before = [search_before(args.before, conds, args.repeat)] if args.before else []
        res["search"] = search(conds, args.repeat)
        if args.before:
            before.append(search_before(args.before, conds, args.repeat))
            before = [b for b in before if b]
            if before:
                res["search_before"] = {c: med(b["search"][c]["osqp"] for b in before)
                                        for c in conds}
    if "constrained" in sections:
        res["constrained"] = constrained(args.constrained_conditions.split(","), args.repeat,
                                         args.slow, args.slow_time, args.exhaustive)
    if "mpc" in sections:
        mpc(conds, args.every)
    print("\nSummary (medians; ratio = baseline / after)")
    print(f"{'path':44s} {'before':>12s} {'after':>10s} {'baseline':>10s} {'ratio':>7s}")
    for c, m in res.get("resolve", {}).items():
        print(f"{'re-solve with new targets ' + c:44s} {_fmt(m['fresh']):>12s} "
              f"{_fmt(m['ours']):>10s} {_fmt(m['baseline']):>10s} "
              f"{m['baseline'] / m['ours']:6.1f}x")
    for c, m in res.get("search", {}).items():
        b = res.get("search_before", {}).get(c)
        print(f"{'free-time search ' + c + ' (baseline: lqg scan)':44s} {_fmt(b):>12s} "
              f"{_fmt(m['osqp']):>10s} {_fmt(m['lqg']):>10s} {m['lqg'] / m['osqp']:6.2f}x")
    for c, m in res.get("constrained", {}).items():
        b = m.get("before: OSQP, unconstrained bounds")
        st = m["_status"].get("before: OSQP, unconstrained bounds")
        before = f"{_fmt(b)} {st}" if b is not None else "-"
        print(f"{'5 cm clearance search ' + c:44s} {before:>12s} "
              f"{_fmt(m['default (dual bounds, Clarabel)']):>10s} {'-':>10s} {'-':>7s}")
    print("   (the search's ratio is lqg / osqp: >= 0.5 means osqp within 2x of the lqg scan)")


if __name__ == "__main__":
    main()
