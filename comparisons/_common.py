"""Helpers shared by the studies: writing a table as CSV and Markdown."""

from __future__ import annotations

from pathlib import Path

import pandas as pd

from ocbounce._tables import markdown_table


def write_table(df: pd.DataFrame, out: Path, stem: str, title: str, note: str = "") -> None:
    """``{stem}.csv`` and ``{stem}.md`` in ``out``."""
    out.mkdir(parents=True, exist_ok=True)
    df.to_csv(out / f"{stem}.csv", index=False)
    lines = [f"# {title}", ""] + ([note, ""] if note else []) + [markdown_table(df, ".6g")]
    (out / f"{stem}.md").write_text("\n".join(lines) + "\n")
