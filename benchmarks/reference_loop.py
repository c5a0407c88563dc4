"""A plain numpy implementation of the two-layer model: the simulation benchmark's baseline.

What a competent numpy user writes in an afternoon from the paper (Ronsse, Wei & Sternad 2010),
independently of ocbounce: Table 2's parameters, the racket plant of Eqs 8-9 discretized by
zero-order hold (``scipy.linalg.expm``), the cost of Eq 7 per 2-ms step, one backward Riccati
sweep with signal-dependent noise (Eq 10, Todorov 2005) tabulated once per gravity, the
discrete layer scanning every grid horizon of the descending branch with the target of Eqs 1
and 6 (one vectorized quadratic form per candidate), the continuous layer applying the gains
step by step in a Python loop, the contact located inside the step and the impact law (Eq 3).
It runs serially. Given the same noise (the same seed and draws), it produces the same impacts
as :func:`ocbounce.simulate` (``tests/test_simulation.py`` checks it).

Run:  python benchmarks/reference_loop.py [--impacts 846]   (the reproduction's workload)
"""

from __future__ import annotations

import argparse
import math
import time
from dataclasses import dataclass, field

import numpy as np
import scipy.linalg

#: Table 2 (and METHODS): the paper's parameters
RESTITUTION, APEX, R0 = 0.6, 0.8, 0.04
INERTIA, DAMPING, IMPACT_DAMPING, IMPACT_DURATION, TAU = 0.05, 0.25, 10.0, 0.030, 0.050
W_ENERGY, W_REST_COEF, C_NOISE, N_POS, N_VEL, DT = 2e-5, 0.012, 1.3, 0.03, 0.08, 0.002
FLOOR = 0.0
GRAVITIES = {"g1": 0.61, "g2": 0.80, "g3": 1.09, "g4": 1.57, "g5": 2.45, "g6": 4.36, "g7": 9.81}


def generator(gamma: float) -> np.ndarray:
    """5x5 continuous generator of Eqs 8-9 on ``[r, r_dot, f, u, 1]`` (u, 1 held)."""
    M = np.zeros((5, 5))
    M[0, 1] = 1.0
    M[1, 1], M[1, 2] = -gamma / INERTIA, 1.0 / INERTIA
    M[2, 2], M[2, 3] = -1.0 / TAU, 1.0 / TAU
    return M


def zoh(gamma: float, h: float) -> tuple[np.ndarray, np.ndarray]:
    """Augmented ZOH step ``z+ = A z + B u`` on ``z = [r, r_dot, f, r_des, r_dot_des, 1]``."""
    E = scipy.linalg.expm(generator(gamma) * h)
    A = np.eye(6)
    A[:3, :3] = E[:3, :3]
    A[:3, 5] = E[:3, 4]
    B = np.zeros((6, 1))
    B[:3, 0] = E[:3, 3]
    return A, B


def riccati(S: np.ndarray, A: np.ndarray, B: np.ndarray, W: np.ndarray, kappa: float):
    """One backward step with control-multiplicative noise: ``(S_prev, L)``, ``u = -L z``."""
    Q, N, R = W[:6, :6], W[:6, 6:], W[6:, 6:]
    H = R + (1 + kappa) * B.T @ S @ B
    L = np.linalg.solve(H, B.T @ S @ A + N.T)
    S_prev = Q + A.T @ S @ A - (B.T @ S @ A + N.T).T @ L
    return 0.5 * (S_prev + S_prev.T), L[0]


@dataclass
class Model:
    """One gravity condition: the plant, the cost and the Riccati tables."""

    g: float
    A_free: np.ndarray = field(init=False)
    B_free: np.ndarray = field(init=False)
    A_imp: np.ndarray = field(init=False)
    B_imp: np.ndarray = field(init=False)
    n_imp: int = field(init=False)

    def __post_init__(self) -> None:
        self.A_free, self.B_free = zoh(DAMPING, DT)
        self.A_imp, self.B_imp = zoh(DAMPING * IMPACT_DAMPING, DT)
        self.n_imp = int(round(IMPACT_DURATION / DT))
        # Eq 7 per step: w_rest (r - r0)^2 dt + w_energy u^2 (w_energy is per step)
        e = np.array([1.0, 0, 0, 0, 0, -R0, 0])
        self.W = W_REST_COEF * math.sqrt(self.g) * DT * np.outer(e, e)
        self.W[6, 6] += W_ENERGY
        p, v = np.array([1.0, 0, 0, -1, 0, 0]), np.array([0, 1.0, 0, 0, -1, 0])
        self.Wf = np.outer(p, p) + np.outer(v, v)
        self.kappa = C_NOISE**2
        self.J = 0
        self.tables(int(2 * math.sqrt(8 * APEX / self.g) / DT))

    def tables(self, J: int) -> None:
        """S_free[j], L_free[j-1]: j free steps to go; S_imp[j], L_imp[i, j]: the impact
        phase in front of them, for every j <= J."""
        S_free, L_free = [self.Wf], []
        for _ in range(J):
            S, L = riccati(S_free[-1], self.A_free, self.B_free, self.W, self.kappa)
            S_free.append(S)
            L_free.append(L)
        self.S_free, self.L_free = np.array(S_free), np.array(L_free)
        S = self.S_free.copy()
        self.L_imp = np.empty((self.n_imp, J + 1, 6))
        A, B, W = self.A_imp, self.B_imp, self.W
        for i in range(self.n_imp - 1, -1, -1):  # batched over every horizon
            H = W[6, 6] + (1 + self.kappa) * (B.T @ S @ B)[:, 0, 0]
            G = (B.T @ S @ A)[:, 0, :] + W[:6, 6]
            L = G / H[:, None]
            S = W[:6, :6] + A.T @ S @ A - G[:, :, None] * L[:, None, :]
            S = 0.5 * (S + S.transpose(0, 2, 1))
            self.L_imp[i] = L
        self.S_imp, self.J = S, J


def descending_time(b: float, v: float, g: float, height: float) -> float:
    """When the ball of Eq 1 passes ``height`` on its way down (nan if it does not)."""
    disc = v * v + 2 * g * (b - height)
    if disc < 0:
        return math.nan
    t = (v + math.sqrt(disc)) / g
    return t if t >= 0 else math.nan


def plan(m: Model, b: float, v: float, x: np.ndarray, after_impact: bool,
         window: float | None = None, fixed: np.ndarray | None = None):
    """The discrete layer: the grid horizon of least expected cost (Eqs 1, 6, 7).

    Returns ``(N, target, gains)`` or ``None`` if no horizon is admissible.
    """
    g, n0 = m.g, (m.n_imp if after_impact else 0)
    T_fix = descending_time(b, v, g, fixed[0]) if fixed is not None else math.nan
    if not math.isnan(T_fix):  # the open-loop ablation: impact when the ball is at the height
        Ns = np.array([max(int(round(T_fix / DT)), n0 + 1)])
    else:
        lo = max(v / g, 0.0, IMPACT_DURATION if after_impact else DT)
        t_apex = descending_time(b, v, g, APEX)
        if not math.isnan(t_apex):
            lo = max(lo, t_apex)
        hi = descending_time(b, v, g, FLOOR)
        hi = 0.0 if math.isnan(hi) else hi
        if window is not None:
            hi = min(hi, window)
        if not hi > lo:
            return None
        Ns = np.arange(max(math.ceil(lo / DT - 1e-9), n0 + 1), math.floor(hi / DT + 1e-9) + 1)
        if Ns.size == 0:
            return None
    if Ns[-1] + 1 > m.J:
        m.tables(int(1.5 * (Ns[-1] + 1)))
    T = Ns * DT
    Z = np.ones((Ns.size, 6))  # [x, r_des, r_dot_des, 1]
    Z[:, :3] = x
    if fixed is not None:
        Z[:, 3:5] = fixed
    else:
        bT = b + v * T - 0.5 * g * T**2
        Z[:, 3] = bT
        Z[:, 4] = (RESTITUTION * (v - g * T) + np.sqrt(2 * g * (APEX - np.minimum(bT, APEX)))
                   ) / (1 + RESTITUTION)
    S0 = m.S_imp[Ns - n0] if after_impact else m.S_free[Ns]
    k = int(np.argmin(np.einsum("ni,nij,nj->n", Z, S0, Z)))
    N = int(Ns[k])
    j = N - n0
    free = m.L_free[:j][::-1]
    gains = np.concatenate([m.L_imp[:, j], free]) if after_impact else free
    return N, Z[k, 3:5].copy(), gains


def contact_time(x, xn, b, v, g, t0):
    """Where in the step the falling ball meets the racket (cubic Hermite racket; bisection)."""
    lo, hi = 0.0, DT
    for _ in range(60):
        s = 0.5 * (lo + hi)
        th = s / DT
        r = ((2 * th**3 - 3 * th**2 + 1) * x[0] + (th**3 - 2 * th**2 + th) * DT * x[1]
             + (-2 * th**3 + 3 * th**2) * xn[0] + (th**3 - th**2) * DT * xn[1])
        ts = t0 + s
        if b + v * ts - 0.5 * g * ts * ts - r > 0:
            lo = s
        else:
            hi = s
    return 0.5 * (lo + hi)


def simulate(g: float, impacts: int = 846, seed=None, fixed: np.ndarray | None = None,
             window: float = 0.05, max_replans: int = 20) -> dict[str, np.ndarray]:
    """One trial: the ball dropped from 0.8 m onto the racket at rest (``fixed``: the
    open-loop ablation's constant desired impact state). Returns the impact table and the
    racket series."""
    rng = np.random.default_rng(seed)
    m = Model(g)
    sd = np.array([N_POS, N_VEL])
    t, b, v = 0.0, 0.8, 0.0
    x = np.array([R0, 0.0, 0.0])
    after, replans = False, 0
    rows, series = [], []
    while len(rows) < impacts:
        p = plan(m, b, v, x, after, window if (replans and fixed is None) else None, fixed)
        if p is None:
            break
        N, target, gains = p
        eps = rng.standard_normal(N)
        eta = rng.standard_normal((N, 2)) * sd
        n0 = m.n_imp if after else 0
        # what does not depend on the racket state, for the whole cycle at once
        feed = gains[:, 3:5] @ target + np.einsum("kj,kj->k", gains[:, 3:5], eta) + gains[:, 5]
        noisy = 1 + math.sqrt(m.kappa) * eps
        fb = gains[:, :3]
        A_imp, a_imp, B_imp = m.A_imp[:3, :3], m.A_imp[:3, 5], m.B_imp[:3, 0]
        A_free, a_free, B_free = m.A_free[:3, :3], m.A_free[:3, 5], m.B_free[:3, 0]
        gap_old = b - x[0]
        hit = None
        for k in range(N):
            A, a, B = (A_imp, a_imp, B_imp) if k < n0 else (A_free, a_free, B_free)
            w = -(fb[k] @ x + feed[k]) * noisy[k]
            xn = A @ x + a + B * w
            series.append((t + k * DT, x[0], x[1], x[2]))
            t1 = (k + 1) * DT
            gap = b + v * t1 - 0.5 * g * t1 * t1 - xn[0]
            if gap <= 0 < gap_old and v - g * t1 < xn[1]:
                hit = (k, contact_time(x, xn, b, v, g, k * DT), w)
                break
            gap_old, x = gap, xn
        if hit is None:  # the plan ended before contact: re-plan from here
            T = N * DT
            t, b, v = t + T, b + v * T - 0.5 * g * T * T, v - g * T
            after, replans = False, replans + 1
            if replans > max_replans:
                break
            continue
        k, s, w = hit
        E = scipy.linalg.expm(generator(DAMPING * (IMPACT_DAMPING if k < n0 else 1.0)) * s)
        x_imp = E[:3, :3] @ x + E[:3, 3] * w + E[:3, 4]
        tau = k * DT + s
        b_imp, v_before = b + v * tau - 0.5 * g * tau * tau, v - g * tau
        v_after = -RESTITUTION * v_before + (1 + RESTITUTION) * x_imp[1]  # Eq 3
        rows.append((t + tau, b_imp, v_before, v_after, *x_imp, t + N * DT, *target, replans))
        t, b, v = t + tau, b_imp, v_after
        x = np.array([b_imp, x_imp[1], x_imp[2]])
        after, replans = True, 0
    imp = np.array(rows).reshape(-1, 11)
    ser = np.array(series).reshape(-1, 4)
    names = ["time", "ball_position", "ball_velocity_before", "ball_velocity_after",
             "racket_position", "racket_velocity", "racket_force", "planned_time",
             "target_position", "target_velocity", "replans"]
    out = {c: imp[:, i] for i, c in enumerate(names)}
    out.update(series_time=ser[:, 0], r=ser[:, 1], r_dot=ser[:, 2], f=ser[:, 3])
    return out


def summary(tr: dict[str, np.ndarray], g: float, drop_first: int = 6, n_bins: int = 500):
    """The paper's measures (HE, T, V/HE, AC-1, RA, AP) and the time-normalized profiles."""
    ti = tr["time"][drop_first:]
    bv = tr["ball_velocity_after"][drop_first:]
    he = tr["ball_position"][drop_first:] + np.where(bv > 0, bv**2 / (2 * g), 0.0) - APEX
    T = np.diff(ti)
    rv = tr["racket_velocity"][drop_first:]
    x = he[:-1] - he[:-1].mean()
    t, r, rd = tr["series_time"], tr["r"], tr["r_dot"]
    ra, ap, pos, vel = [], [], [], []
    for a, bnd in zip(ti[:-1], ti[1:], strict=True):
        i, j = np.searchsorted(t, [a, bnd])
        ra.append(r[i:j].max() - r[i:j].min())
        w = np.abs(rd[i:j])
        dur = np.diff(np.r_[t[i:j], bnd])
        ap.append(100 * dur[w > 0.05 * w.max()].sum() / dur.sum())
        grid = np.linspace(a, bnd, n_bins)
        lo, hi = max(i - 1, 0), min(j + 1, t.size)
        pos.append(np.interp(grid, t[lo:hi], r[lo:hi]))
        vel.append(np.interp(grid, t[lo:hi], rd[lo:hi]) * math.sqrt(9.81 / g))
    pos, vel = np.array(pos), np.array(vel)
    return dict(mean_he_mm=1e3 * he.mean(), sd_he_mm=1e3 * he.std(ddof=1),
                mean_period_ms=1e3 * T.mean(), sd_period_ms=1e3 * T.std(ddof=1),
                vhe_gain=float(x @ (rv[1:] - rv[1:].mean()) / (x @ x)),
                ac1=float(np.corrcoef(he[:-1], he[1:])[0, 1]), ra_cm=100 * np.mean(ra),
                ap_pct=float(np.mean(ap)),
                mean_impact_height=float(tr["ball_position"][drop_first:].mean()),
                position_mean=pos.mean(0), velocity_sd=vel.std(0, ddof=1))


def reproduce(impacts: int = 846, seed: int = 2010) -> dict[str, dict]:
    """Every gravity with the full model, then its open-loop ablation (the full run's mean
    impact height and Eq 6 at steady state there), serially; the seeds of ``ocbounce
    reproduce`` (one stream per condition, shared by both runs)."""
    children = np.random.SeedSequence(seed).spawn(len(GRAVITIES))
    out = {}
    for (name, g), ch in zip(GRAVITIES.items(), children, strict=True):
        full = summary(simulate(g, impacts, np.random.SeedSequence(seed, spawn_key=ch.spawn_key)),
                       g)
        b = full["mean_impact_height"]
        target = np.array([b, (-RESTITUTION * math.sqrt(2 * g * (APEX - b))
                               + math.sqrt(2 * g * (APEX - b))) / (1 + RESTITUTION)])
        abl = summary(simulate(g, impacts, np.random.SeedSequence(seed, spawn_key=ch.spawn_key),
                               fixed=target), g)
        out[name] = {"full": full, "open_loop": abl}
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--impacts", type=int, default=846)
    args = ap.parse_args()
    t0 = time.perf_counter()
    res = reproduce(args.impacts)
    wall = time.perf_counter() - t0
    for name, r in res.items():
        print(f"{name}: SD HE {r['full']['sd_he_mm']:.1f} mm (ablation "
              f"{r['open_loop']['sd_he_mm']:.1f}), T {r['full']['mean_period_ms']:.0f} ms")
    print(f"numpy reference loop (7 gravities x {args.impacts} impacts + ablation, serial): "
          f"{wall:.1f} s")


if __name__ == "__main__":
    main()
