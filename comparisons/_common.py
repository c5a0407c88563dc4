"""Helpers shared by the studies: writing a table as CSV and Markdown."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd


def write_table(df: pd.DataFrame, out: Path, stem: str, title: str, note: str = "") -> None:
    """``{stem}.csv`` and ``{stem}.md`` in ``out``."""
    out.mkdir(parents=True, exist_ok=True)
    df.to_csv(out / f"{stem}.csv", index=False)
    lines = [f"# {title}", ""] + ([note, ""] if note else [])
    lines += ["| " + " | ".join(map(str, df.columns)) + " |", "|" + "---|" * len(df.columns)]
    for _, r in df.iterrows():
        lines.append("| " + " | ".join(
            (f"{v:.6g}" if np.isfinite(v) else "") if isinstance(v, (float, np.floating))
            else str(v) for v in r) + " |")
    (out / f"{stem}.md").write_text("\n".join(lines) + "\n")
