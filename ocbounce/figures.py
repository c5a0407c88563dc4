"""Figures like the paper's Figs 5-10, model beside the human data where the paper gives numbers.

All functions write each figure in the formats asked for (PNG by default; SVG or PDF for a
manuscript) and return the paths of the first format; they use matplotlib's Agg backend.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["reproduction_figures"]

GAIN_LABELS = ["$L_1$ (r)", r"$L_2$ ($\dot r$)", "$L_3$ (f)", r"$L_4$ ($r_{des}$)",
               r"$L_5$ ($\dot r_{des}$)", "offset (1)"]


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


FORMATS = ("png", "svg", "pdf", "eps")


def check_formats(formats: Sequence[str]) -> tuple[str, ...]:
    """Validated figure formats (lower case, without dots)."""
    from .errors import ProblemError

    out = tuple(str(f).lower().lstrip(".") for f in formats)
    bad = [f for f in out if f not in FORMATS]
    if bad or not out:
        raise ProblemError("figure formats", list(formats), f"must be among {', '.join(FORMATS)}")
    return out


def reproduction_figures(conds: Sequence[tuple[str, float]], runs: Sequence[dict[str, Any]],
                         form: Any, outdir: Path,
                         formats: Sequence[str] = ("png",)) -> list[Path]:
    """Write Figs 5-10 (and the Table 3 periods) for a reproduction.

    Returns the paths in the first of ``formats``; every figure is also written in the others.
    """
    formats = check_formats(formats)
    plt = _plt()
    ok = [(c, g, r) for (c, g), r in zip(conds, runs, strict=True) if "metrics" in r]
    if not ok:
        return []
    names = [c for c, _, _ in ok]
    g = np.array([x for _, x, _ in ok])
    m = {k: np.array([r["metrics"][k] for _, _, r in ok]) for k in ok[0][2]["metrics"]}
    human = getattr(form, "HUMAN_DATA", {})
    hg = np.array([human[n]["gravity"] for n in names if n in human])
    paths: list[Path] = []
    cmap = plt.get_cmap("viridis")
    colors = [cmap(i / max(1, len(ok) - 1)) for i in range(len(ok))]

    def save(fig, name):
        stem = Path(name).stem
        fig.tight_layout()
        for i, fmt in enumerate(formats):
            p = outdir / f"{stem}.{fmt}"
            fig.savefig(p, dpi=150)
            if i == 0:
                paths.append(p)
        plt.close(fig)

    # Table 3: periods
    fig, ax = plt.subplots(figsize=(5, 3.5))
    if len(hg):
        ax.errorbar(hg, [human[n]["mean_period_ms"] for n in names if n in human],
                    yerr=[human[n]["sd_period_ms"] for n in names if n in human], fmt="k-o",
                    capsize=3, label="human (Table 3)")
    ax.errorbar(g, m["mean_period_ms"], yerr=m["sd_period_ms"], fmt="--s", color="0.5",
                capsize=3, label="model")
    ax.set(xlabel="gravity (m/s$^2$)", ylabel="period T (ms)", title="Table 3: cycle period")
    ax.legend()
    save(fig, "table3_periods.png")

    # Fig 5: SD of HE
    fig, ax = plt.subplots(figsize=(5, 3.5))
    if len(hg):
        ax.plot(hg, [human[n]["sd_he_mm"] for n in names if n in human], "k-o",
                label="human (Table 3)")
    ax.plot(g, m["sd_he_mm"], "--s", color="0.5", label="model")
    ax.set(xlabel="gravity (m/s$^2$)", ylabel="SD of HE (mm)", title="Fig 5")
    ax.legend()
    save(fig, "fig5_sd_he.png")

    # Fig 6: V/HE and AC-1
    fig, (a, b) = plt.subplots(1, 2, figsize=(9, 3.5))
    a.plot(g, m["vhe_gain_eq13"], "-", color="0.75", lw=3, label="Eq 13")
    a.plot(g, m["vhe_gain"], "--s", color="0.4", label="model")
    q = getattr(form, "QUALITATIVE_RESULTS", {})
    if "vhe_gain_g7" in q and "g7" in names:
        a.plot([form.GRAVITY_CONDITIONS["g7"]], [q["vhe_gain_g7"]], "ko", label="human (g7)")
    a.set(xlabel="gravity (m/s$^2$)", ylabel="V/HE (1/s)", title="Fig 6A")
    a.legend()
    b.axhline(0, color="k", lw=1, label="human: not different from 0")
    b.plot(g, m["ac1"], "--s", color="0.4", label="model")
    b.set(xlabel="gravity (m/s$^2$)", ylabel="AC-1 of HE", title="Fig 6B", ylim=(-0.5, 0.8))
    b.legend()
    save(fig, "fig6_regression.png")

    # Fig 7: time-normalized profiles
    fig, (a, b) = plt.subplots(2, 1, figsize=(6, 6), sharex=True)
    for (c, gv, r), col in zip(ok, colors, strict=True):
        x = np.linspace(0, 1, r["profiles"]["position_mean"].size)
        a.plot(x, 100 * r["profiles"]["position_mean"], color=col, label=f"{c} ({gv:g})")
        b.plot(x, r["profiles"]["velocity_mean"], color=col)
    a.set(ylabel="racket position (cm)", title="Fig 7B/D (model)")
    b.set(xlabel="normalized time (impact to impact)",
          ylabel=r"rescaled velocity $\dot r\,\sqrt{g_7/g_i}$ (m/s)")
    a.legend(fontsize=7, ncol=2)
    save(fig, "fig7_profiles.png")

    # Fig 8: RA and AP
    fig, (a, b) = plt.subplots(1, 2, figsize=(9, 3.5))
    a.plot(g, m["ra_cm"], "--s", color="0.4", label="model")
    a.set(xlabel="gravity (m/s$^2$)", ylabel="RA (cm)",
          title="Fig 8A (human: RA(g7) ~ 2 x RA(g1))")
    b.plot(g, m["ap_pct"], "--s", color="0.4", label="model")
    if "g7" in names and "g1" in names:
        b.plot([form.GRAVITY_CONDITIONS["g7"]], [q.get("ap_pct_g7_min", np.nan)], "k^",
               label="human: > 90 % at g7")
        b.plot([form.GRAVITY_CONDITIONS["g1"]], [q.get("ap_pct_g1_approx", np.nan)], "ko",
               label="human: ~50 % at g1")
    b.set(xlabel="gravity (m/s$^2$)", ylabel="AP (%)", title="Fig 8B")
    b.legend(fontsize=8)
    save(fig, "fig8_kinematics.png")

    # Fig 9: gains
    with_gains = [(c, gv, r, col) for (c, gv, r), col in zip(ok, colors, strict=True)
                  if "gains" in r]
    if with_gains:
        fig, axes = plt.subplots(2, 3, figsize=(11, 5.5), sharex=True)
        for (c, _gv, r, col) in with_gains:
            L = r["gains"]
            x = np.linspace(0, 1, L.shape[1])
            for i, ax in enumerate(axes.ravel()[: L.shape[0]]):
                ax.plot(x, L[i], color=col, label=f"{c}")
        for i, ax in enumerate(axes.ravel()):
            ax.set_title(GAIN_LABELS[i] if i < len(GAIN_LABELS) else "")
            ax.set_xlabel("normalized time")
        axes[0, 0].legend(fontsize=7)
        fig.suptitle("Fig 9: gains $L_t$ of the steady cycle (u = -L z)")
        save(fig, "fig9_gains.png")

    # Fig 10: SD profiles
    fig, ax = plt.subplots(figsize=(6, 3.5))
    for (c, _gv, r), col in zip(ok, colors, strict=True):
        sd = r["profiles"]["velocity_sd"]
        ax.plot(np.linspace(0, 1, sd.size), sd, color=col, label=c)
    ax.set(xlabel="normalized time", ylabel="SD of rescaled velocity (m/s)",
           title="Fig 10B (model)")
    ax.legend(fontsize=7, ncol=2)
    save(fig, "fig10_sd_velocity.png")
    return paths
