"""The store of a sweep's finished runs: ``runs/RUN_ID.json`` and the ``runs.csv`` table
(see :mod:`ocbounce.studies.sweep`), read strictly: partial rows are dropped, never kept with
NaN measures."""

from __future__ import annotations

import csv
import hashlib
import io
import json
import math
import warnings
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from ocbounce.errors import OutputError
from ocbounce.outputs import OutputWarning, canonical, file_hashes, read_manifest

__all__ = ["read_runs", "RUN_FORMAT", "load_store", "row_sha256", "runs_frame",
           "csv_line", "strict_csv"]

RUN_FORMAT = "ocbounce-sweep-run/2"
"""Format of a run file (2: with the SHA-256 of its row; a file of format 1 is carried only
when the store's manifest proves it, else redone)."""
_RUN_FORMAT_1 = "ocbounce-sweep-run/1"


def _from_json(value: Any, column: str) -> Any:
    if value is None and column not in ("run_id", "status", "message"):
        return float("nan")
    return value


def row_sha256(row: Mapping[str, Any]) -> str:
    """SHA-256 of a run's row: its canonical JSON (sorted keys, NaN as null), recorded in
    the run file beside the row and checked by :func:`load_store`."""
    text = json.dumps(canonical(dict(row)), sort_keys=True, allow_nan=False)
    return hashlib.sha256(text.encode("utf-8")).hexdigest()


def _run_problem(p: Path, spec_hash: str, columns: Sequence[str],
                 listed: Mapping[str, Any]) -> str | None:
    """Why the run file ``p`` cannot be carried (``None``: it is this spec's, as written).

    A file of format 1 (without the row's SHA-256) is carried when the store's manifest
    lists it with the file's SHA-256 (a store finished before the rows were hashed)."""
    try:
        doc = json.loads(p.read_text(encoding="utf-8"))
    except RecursionError:
        return "its JSON is nested too deeply"
    except (OSError, ValueError) as e:
        return f"it cannot be read ({type(e).__name__})"
    if isinstance(doc, dict) and doc.get("format") == _RUN_FORMAT_1:
        rec = listed.get(f"{p.parent.name}/{p.name}")
        if not isinstance(rec, dict) or file_hashes(p.parent, [p.name])[p.name] != {
                "sha256": rec.get("sha256"), "bytes": rec.get("bytes")}:
            return ("it is a run file of format 1 (no SHA-256 of its row) that the store's "
                    "manifest does not prove")
        doc = {**doc, "format": RUN_FORMAT, "sha256": _row_hash_or_none(doc.get("row"))}
    if not isinstance(doc, dict) or doc.get("format") != RUN_FORMAT:
        return "it is not a run file of this version"
    row = doc.get("row")
    if doc.get("spec_hash") != spec_hash:
        return "it records another spec's hash"
    if not isinstance(row, dict) or row.get("run_id") != p.stem or not set(columns) <= set(row) \
            or not isinstance(row.get("status"), str):
        return "its row is incomplete"
    try:
        same = row_sha256(row) == doc.get("sha256")
    except (ValueError, TypeError, RecursionError):
        same = False
    if not same:
        return "its row changed since it was written (SHA-256 mismatch)"
    return None


def _row_hash_or_none(row: Any) -> str | None:
    try:
        return row_sha256(row) if isinstance(row, dict) else None
    except (ValueError, TypeError, RecursionError):
        return None


def load_store(store: Path, runs: Sequence[Mapping[str, Any]], spec_hash: str,
                columns: Sequence[str]) -> tuple[dict[str, dict], list[str]]:
    """The stored rows (``run_id -> row``) and the damaged files (dropped, to be redone).

    A run file is carried only when it is this spec's (its spec hash) and its row is the one
    written (its SHA-256, :func:`row_sha256`; for a file of format 1, the file's SHA-256 in
    the store's manifest); any other is damaged: dropped, and its run is computed again. A
    file named after no run of the spec, or a symbolic link, is refused.
    """
    ids = {r["run_id"] for r in runs}
    rows: dict[str, dict] = {}
    damaged: list[str] = []
    listed = (read_manifest(store.parent) or {}).get("files", {})
    for p in sorted(store.glob("*.json")):
        if p.is_symlink() or p.stem not in ids:
            what = "a symbolic link" if p.is_symlink() else \
                "not a run of this sweep (its id is not one of the spec's runs)"
            raise OutputError(f"{p} is {what}; pass overwrite=True (--overwrite) to replace "
                              "the folder whole, or choose another folder")
        why = _run_problem(p, spec_hash, columns, listed)
        if why is not None:
            damaged.append(f"{p.name}: {why}")
            p.unlink(missing_ok=True)
            continue
        row = json.loads(p.read_text(encoding="utf-8"))["row"]
        rows[p.stem] = {c: _from_json(row[c], c) for c in columns}
    return rows, damaged


def runs_frame(rows: Mapping[str, dict], runs: Sequence[Mapping[str, Any]],
           columns: Sequence[str]) -> pd.DataFrame:
    return pd.DataFrame([rows[r["run_id"]] for r in runs if r["run_id"] in rows],
                        columns=list(columns))


def csv_line(row: Mapping[str, Any], columns: Sequence[str]) -> str:
    buf = io.StringIO()
    cells = []
    for c in columns:
        v = row.get(c)
        if v is None or (isinstance(v, float) and math.isnan(v)):
            cells.append("")
        else:
            cells.append(v)
    csv.writer(buf, lineterminator="\n").writerow(cells)
    return buf.getvalue()


def strict_csv(path: Path, columns: Sequence[str] | None = None
                ) -> tuple[pd.DataFrame | None, list[str]]:
    """The complete rows of a runs table and what was wrong with the others.

    Dropped: a last line without its line end (cut while it was written), any line with the
    wrong number of fields (truncated), and completed runs without their measures. ``None``
    when the file cannot be read at all (or its header is not a sweep's).
    """
    try:
        text = path.read_bytes().decode("utf-8")
    except OSError as e:
        return None, [f"cannot be read ({e.strerror or e})"]
    except UnicodeDecodeError:
        return None, ["is not UTF-8 text"]
    lines = text.splitlines(keepends=True)
    if not lines:
        return None, ["is empty"]
    problems = []
    if not lines[-1].endswith("\n"):
        problems.append(f"its last line is cut (no line end): {lines[-1][:40]!r}")
        lines = lines[:-1]
    if not lines:
        return None, problems
    header = next(csv.reader([lines[0]]))
    if columns is not None and header != list(columns):
        return None, problems + ["its header is not this sweep's"]
    if "run_id" not in header or "status" not in header:
        return None, problems + ["its header is not a sweep's (no run_id, status)"]
    keep = [lines[0]]
    for i, line in enumerate(lines[1:], start=2):
        try:
            fields = next(csv.reader([line]))
        except (csv.Error, StopIteration):
            fields = []
        if len(fields) != len(header):
            problems.append(f"line {i} has {len(fields)} of {len(header)} fields")
            continue
        keep.append(line)
    df = pd.read_csv(io.StringIO("".join(keep)), dtype={"run_id": str, "status": str,
                                                        "message": str})
    df["message"] = df["message"].fillna("") if "message" in df else ""
    if "sd_he_mm" in df:
        bad = (df.status == "completed") & pd.to_numeric(df.sd_he_mm, errors="coerce").isna()
        for i in np.flatnonzero(bad.to_numpy()):
            problems.append(f"run {df.run_id.iloc[i]} is completed but has no measures")
        df = df[~bad].reset_index(drop=True)
    return df, problems


def read_runs(path: str | Path) -> pd.DataFrame:
    """The complete rows of a sweep's ``runs.csv`` (or of the one in folder ``path``).

    Partial rows (a cut last line, a truncated row, a completed run without its measures)
    are dropped with a warning, never kept with NaN measures.

    Raises
    ------
    OutputError
        When the file cannot be read at all; rerunning the sweep rebuilds it from the store.
    """
    p = Path(path)
    if p.is_dir():
        p = p / "runs.csv"
    df, problems = strict_csv(p)
    if df is None:
        raise OutputError(f"{p} {'; '.join(problems)}; rerun the sweep with the same spec "
                          "and --out to rebuild it from the store")
    if problems:
        warnings.warn(f"{p}: dropped partial rows: {'; '.join(problems)}", OutputWarning,
                      stacklevel=2)
    return df
