"""Safe outputs: atomic files, whole-run folders, manifests, and the output-folder guard.

Every file ocbounce writes goes through this module.

Files
    :func:`atomic_path` yields a temporary path beside the destination (same folder, so the
    final :func:`os.replace` is atomic; same suffix, so writers that infer a format from it,
    such as matplotlib, write the right one). The file is flushed to disk and moved into
    place only when the writer returns; an error removes it. A reader never sees a 0-byte or
    half-written file, and the previous file stays intact.
Folders
    :class:`OutputFolder` writes a whole run (``simulate``, ``reproduce``, ``compare``, ``fit``)
    into a hidden sibling folder (``.NAME.partial-XXXX``) and moves it into place when every
    file is written, together with its ``manifest.json``. A folder therefore never mixes two
    runs: it is the previous run's, whole, until the new one replaces it, whole. A run that
    is killed leaves at most the hidden partial sibling; the run holds a lock on it while it
    writes, and the next run of the same folder removes the partials no live run holds
    (:func:`remove_stale_partials`).
Manifest
    ``manifest.json`` records the kind of run, its spec (the command's arguments), the seed,
    the versions of Python, ocbounce and its key dependencies, and every file with its size
    and SHA-256 (:func:`verify_manifest` checks them).
Guard
    An existing destination is accepted when it is empty, or when it holds exactly the files
    its manifest lists and that manifest records the same kind of run with the same spec (the
    same run again: it is replaced whole). Anything else (another run's files, a different
    spec, files no manifest lists, a folder written by an older version) is refused with
    :class:`~ocbounce.errors.OutputError` naming the folder; ``overwrite=True``
    (``--overwrite``) replaces it whole. The current directory, its ancestors, the home and
    the root directory are never moved or replaced: a run is written into one of them only
    when it is empty (file by file, the manifest last).
Before the work
    The guard, the writability of the destination (a probe file is created and removed: a
    permission bit is not proof, e.g. for root or on a read-only mount) and the optional
    writer dependencies (:func:`require_module`, e.g. pyarrow for parquet) are all checked
    when an :class:`OutputFolder` is created, so a run that cannot be saved fails before it
    starts. A failure while writing (a full disk) raises ``OutputError`` and leaves the
    destination as it was.

Sweeps (:mod:`ocbounce.studies.sweep`) resume in place, so they use :func:`open_store` (the same
guard, for a folder that is written run by run, which also refuses a folder holding a symbolic
link: a resumed run would write through it) and the atomic file helpers.
"""

from __future__ import annotations

import contextlib
import datetime as _dt
import hashlib
import importlib.util
import json
import logging
import math
import os
import platform
import re
import shutil
import tempfile
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

try:
    import fcntl
except ImportError:  # pragma: no cover - Windows
    fcntl = None  # type: ignore[assignment]

from ocbounce._version import __version__
from ocbounce.errors import OutputError, ProblemError

__all__ = ["MANIFEST", "OutputWarning", "OutputFolder", "Stage", "atomic_path", "write_text",
           "write_bytes", "write_json", "write_csv", "write_figure", "append_line",
           "check_writable", "make_folder", "require_module", "versions", "canonical",
           "file_hashes", "write_manifest", "verify_manifest", "read_manifest", "open_store",
           "remove_stale_partials"]

log = logging.getLogger(__name__)

MANIFEST = "manifest.json"
MANIFEST_FORMAT = "ocbounce-manifest/1"
_DEPENDENCIES = ("numpy", "scipy", "pandas", "casadi", "osqp", "numba", "joblib",
                 "matplotlib", "xarray", "pyarrow", "distributed")
_TMP_MARK = ".tmp-"


class OutputWarning(UserWarning):
    """Damage found in an output store and repaired (e.g. a sweep's cut ``runs.csv``,
    rebuilt from its run files); the message says what was found and done."""

_PARTIAL_MARK = ".partial-"
_STALE_AFTER = 60.0  # s: a partial folder younger than this is never removed


# --------------------------------------------------------------------------------------------
# Atomic files
# --------------------------------------------------------------------------------------------


def _fsync_file(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _fsync_dir(path: Path) -> None:
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:  # pragma: no cover - platforms without directory handles
        return
    try:
        os.fsync(fd)
    except OSError:  # pragma: no cover - some filesystems refuse directory fsync
        pass
    finally:
        os.close(fd)


def _umask() -> int:
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def _io_error(what: str, path: Path, e: OSError) -> OutputError:
    reason = e.strerror or str(e)
    return OutputError(f"cannot write {what} {path}: {reason}; nothing was changed there")


@contextlib.contextmanager
def atomic_path(path: str | Path, *, durable: bool = True) -> Iterator[Path]:
    """A temporary path to write ``path`` through, moved into place when the block ends.

    The temporary file is a hidden sibling with the same suffix (``.name.tmp-XXXX.png``).
    When the block exits normally it is flushed to disk (``durable``) and renamed onto
    ``path`` with :func:`os.replace` (atomic on POSIX and Windows); on any exception it is
    removed and ``path`` is left as it was. ``OSError`` (a full disk, no permission) becomes
    :class:`~ocbounce.errors.OutputError`.
    """
    dest = Path(path)
    try:
        fd, tmp_name = tempfile.mkstemp(prefix=f".{dest.stem}{_TMP_MARK}",
                                        suffix=dest.suffix, dir=dest.parent)
        os.close(fd)
    except OSError as e:
        raise _io_error("file", dest, e) from None
    tmp = Path(tmp_name)
    try:
        yield tmp
        if not tmp.is_file():
            raise OutputError(f"the writer of {dest} wrote nothing; nothing was changed there")
        # mkstemp makes the file private (0600): give it the mode a plain open() would, or
        # that of the file it replaces
        try:
            mode = dest.stat().st_mode & 0o7777
        except OSError:
            mode = 0o666 & ~_umask()
        os.chmod(tmp, mode)
        if durable:
            _fsync_file(tmp)
        os.replace(tmp, dest)
        if durable:
            _fsync_dir(dest.parent)
    except OSError as e:
        tmp.unlink(missing_ok=True)
        if isinstance(e, OutputError):
            raise
        raise _io_error("file", dest, e) from None
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def write_bytes(path: str | Path, data: bytes, *, durable: bool = True) -> Path:
    """Write ``data`` to ``path`` atomically (see :func:`atomic_path`)."""
    with atomic_path(path, durable=durable) as tmp:
        tmp.write_bytes(data)
    return Path(path)


def write_text(path: str | Path, text: str, *, durable: bool = True) -> Path:
    """Write ``text`` (UTF-8) to ``path`` atomically."""
    return write_bytes(path, text.encode("utf-8"), durable=durable)


def write_json(path: str | Path, obj: Any, *, durable: bool = True) -> Path:
    """Write ``obj`` as indented JSON to ``path`` atomically (NaN and infinities as null)."""
    return write_text(path, json.dumps(canonical(obj), indent=2, allow_nan=False) + "\n",
                      durable=durable)


def write_csv(path: str | Path, df: Any, *, durable: bool = True, **to_csv: Any) -> Path:
    """Write a pandas DataFrame as CSV to ``path`` atomically (``index=False`` by default)."""
    to_csv.setdefault("index", False)
    with atomic_path(path, durable=durable) as tmp:
        df.to_csv(tmp, **to_csv)
    return Path(path)


def write_figure(path: str | Path, fig: Any, *, durable: bool = True, **savefig: Any) -> Path:
    """Save a matplotlib figure to ``path`` atomically (the format from the suffix)."""
    with atomic_path(path, durable=durable) as tmp:
        fig.savefig(tmp, **savefig)
    return Path(path)


def append_line(path: str | Path, line: str, *, durable: bool = False) -> None:
    """Append one complete line to ``path`` in a single ``write`` (``O_APPEND``).

    For a derived log such as a sweep's ``runs.csv``: the line arrives whole or, if the
    process dies inside the call, as a partial last line that a strict reader drops.
    """
    data = (line if line.endswith("\n") else line + "\n").encode("utf-8")
    dest = Path(path)
    try:
        fd = os.open(dest, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
        try:
            n = os.write(fd, data)
            if n != len(data):
                raise OSError(28, "short write (disk full?)")
            if durable:
                os.fsync(fd)
        finally:
            os.close(fd)
    except OSError as e:
        raise _io_error("file", dest, e) from None


# --------------------------------------------------------------------------------------------
# Checks before the work
# --------------------------------------------------------------------------------------------


def _nearest_existing(path: Path) -> Path:
    p = path
    while not p.exists() and p != p.parent:
        p = p.parent
    return p


def check_writable(path: str | Path) -> None:
    """Refuse, before any work, a destination folder that cannot be written.

    ``path`` is a folder that may not exist yet: its nearest existing ancestor must be a
    folder in which a file can actually be created (a probe is created and removed).

    Raises
    ------
    OutputError
        Naming the folder and the reason.
    """
    dest = Path(path)
    base = _nearest_existing(dest)
    if not base.is_dir():
        raise OutputError(f"cannot write into {dest}: {base} is a file, not a folder")
    try:
        fd, probe = tempfile.mkstemp(prefix=".ocbounce-probe-", dir=base)
        try:
            os.write(fd, b"0")
        finally:
            os.close(fd)
            os.unlink(probe)
    except OSError as e:
        raise OutputError(f"cannot write into {dest}: {e.strerror or e} (tried {base}); "
                          "choose a writable folder") from None


def make_folder(path: str | Path) -> Path:
    """Create ``path`` (and its parents) if needed; ``OSError`` becomes ``OutputError``."""
    p = Path(path)
    try:
        p.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise _io_error("output folder", p, e) from None
    return p


def require_module(module: str, purpose: str, install: str) -> None:
    """Refuse, before any work, an output that needs a module that is not installed.

    Raises
    ------
    OutputError
        E.g. ``parquet tables need pyarrow, which is not installed (pip install pyarrow)``.
    """
    if importlib.util.find_spec(module) is None:
        raise OutputError(f"{purpose} need {module}, which is not installed ({install}); "
                          "nothing was run")


# --------------------------------------------------------------------------------------------
# Manifests
# --------------------------------------------------------------------------------------------


def canonical(obj: Any) -> Any:
    """``obj`` as plain JSON data: mappings with string keys (sorted on output), lists,
    numbers (numpy scalars converted, NaN and infinities as ``None``), strings, booleans,
    ``None``; paths and other objects by ``str``."""
    if isinstance(obj, Mapping):
        return {str(k): canonical(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple, set, frozenset)):
        items = [canonical(v) for v in obj]
        return sorted(items, key=repr) if isinstance(obj, (set, frozenset)) else items
    if isinstance(obj, bool) or obj is None or isinstance(obj, str):
        return obj
    if isinstance(obj, int):
        return obj
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    item = getattr(obj, "item", None)  # numpy scalars
    if callable(item) and getattr(obj, "shape", None) == ():
        return canonical(item())
    if hasattr(obj, "tolist"):
        return canonical(obj.tolist())
    return str(obj)


def _same(a: Any, b: Any) -> bool:
    return json.dumps(canonical(a), sort_keys=True) == json.dumps(canonical(b), sort_keys=True)


def _differences(old: Any, new: Any, prefix: str = "") -> list[str]:
    """Dotted names of the fields in which two specs differ (``spec`` if not mappings)."""
    old, new = canonical(old), canonical(new)
    if isinstance(old, dict) and isinstance(new, dict):
        out = []
        for k in sorted(set(old) | set(new)):
            a, b = old.get(k), new.get(k)
            if _same(a, b):
                continue
            if isinstance(a, dict) and isinstance(b, dict) and k != "parameters":
                out += _differences(a, b, f"{prefix}{k}.")
            else:
                out.append(f"{prefix}{k}")
        return out
    return [] if _same(old, new) else [prefix.rstrip(".") or "spec"]


def versions() -> dict[str, str]:
    """Versions of Python, ocbounce and the key dependencies (``None`` if not installed)."""
    from importlib import metadata


    out: dict[str, Any] = {"python": platform.python_version(), "ocbounce": __version__}
    for name in _DEPENDENCIES:
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = None
    return out


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _files(folder: Path) -> list[str]:
    return sorted(p.relative_to(folder).as_posix() for p in folder.rglob("*")
                  if p.is_file() and p.name != MANIFEST)


def file_hashes(folder: str | Path, names: Sequence[str] | None = None) -> dict[str, dict]:
    """``relative path -> {"sha256", "bytes"}`` of every file under ``folder`` (or of
    ``names``), the manifest itself excepted."""
    d = Path(folder)
    names = _files(d) if names is None else sorted(names)
    return {n: {"sha256": _sha256(d / n), "bytes": (d / n).stat().st_size} for n in names}


def write_manifest(folder: str | Path, kind: str, spec: Mapping[str, Any], *,
                   seed: Any = None, files: Mapping[str, dict] | None = None,
                   extra: Mapping[str, Any] | None = None) -> Path:
    """Write ``folder/manifest.json`` atomically: kind, spec, seed, versions, UTC time, and
    every file of the folder with its SHA-256 (``files`` if already computed)."""
    d = Path(folder)
    doc = {"format": MANIFEST_FORMAT, "kind": kind, "spec": canonical(spec),
           "seed": canonical(seed), "versions": versions(),
           "created": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
           **canonical(dict(extra or {})),
           "files": dict(files) if files is not None else file_hashes(d)}
    return write_json(d / MANIFEST, doc)


def read_manifest(folder: str | Path) -> dict[str, Any] | None:
    """The folder's manifest, or ``None`` when there is none or it is not one of ours."""
    p = Path(folder) / MANIFEST
    try:
        doc = json.loads(p.read_text(encoding="utf-8"))
    except (OSError, ValueError, RecursionError):  # RecursionError: JSON nested too deeply
        return None
    if not (isinstance(doc, dict) and doc.get("format") == MANIFEST_FORMAT
            and isinstance(doc.get("files"), dict)
            and all(isinstance(r, dict) and _safe_name(n) for n, r in doc["files"].items())):
        return None
    return doc


def _safe_name(name: str) -> bool:
    """A relative POSIX path inside the folder (no ``..``, not absolute)."""
    parts = name.split("/")
    return bool(name) and not name.startswith("/") and "\\" not in name and \
        all(q not in ("", ".", "..") for q in parts)


def verify_manifest(folder: str | Path, *, complete: bool = True) -> list[str]:
    """What does not match the folder's manifest (empty: every file is as written).

    Each problem is one sentence naming the file: missing, changed (size or SHA-256), or
    (``complete``) present but not listed.
    """
    d = Path(folder)
    doc = read_manifest(d)
    if doc is None:
        return [f"{d / MANIFEST} is missing or unreadable"]
    problems = []
    for name, rec in doc["files"].items():
        p = d / name
        if p.is_symlink():
            problems.append(f"{name} is a symbolic link, not the file that was written")
        elif not p.is_file():
            problems.append(f"{name} is missing")
        elif p.stat().st_size != rec.get("bytes") or _sha256(p) != rec.get("sha256"):
            problems.append(f"{name} changed since it was written (size or SHA-256)")
    if complete:
        problems += [f"{n} is not listed in {MANIFEST}" for n in _files(d)
                     if n not in doc["files"]]
    return problems


# --------------------------------------------------------------------------------------------
# The output-folder guard
# --------------------------------------------------------------------------------------------


def _listing(folder: Path) -> list[str]:
    """The files under ``folder``, without the partial folders of runs in progress."""
    return sorted(q for q in (p.relative_to(folder).as_posix() for p in folder.rglob("*")
                              if not p.is_dir())
                  if not (q.startswith(".") and _PARTIAL_MARK in q.split("/")[0]))


def _some(names: Sequence[str], n: int = 4) -> str:
    shown = ", ".join(names[:n])
    return shown + (f" and {len(names) - n} more" if len(names) > n else "")


def _refusal(dest: Path, why: str) -> OutputError:
    return OutputError(f"output folder {dest} {why}; pass overwrite=True (--overwrite) to "
                       "replace it whole, or choose another folder")


def _protected(dest: Path) -> bool:
    here = Path.cwd().resolve()
    target = dest.resolve()
    return target == Path(target.anchor) or target == Path.home().resolve() or \
        target == here or target in here.parents


def _verdict(dest: Path, kind: str, spec: Mapping[str, Any], overwrite: bool) -> str:
    """``"new"``, ``"same"`` (the same run again) or ``"replace"``; raises OutputError."""
    if not dest.exists() and not dest.is_symlink():
        return "new"
    if not dest.is_dir():
        raise OutputError(f"output folder {dest} is a file, not a folder; choose another path")
    present = _listing(dest)
    if _protected(dest):  # never moved away: written into only when empty
        if present:
            raise OutputError(f"output folder {dest} is the current, home or root directory "
                              "(or a parent of the current one) and is not empty; choose a "
                              "dedicated output folder")
        return "in_place"
    if not present:
        return "new"
    doc = read_manifest(dest)
    if doc is None:
        why = (f"holds files that no ocbounce manifest lists ({_some(present)}): another "
               "run's, or one written by an older version")
    elif doc.get("kind") != kind:
        why = f"holds the output of another command ({doc.get('kind')!r}, not {kind!r})"
    elif not _same(doc.get("spec"), spec):
        why = (f"holds another {kind} run (its manifest records a different "
               f"{', '.join(_differences(doc.get('spec'), spec))})")
    else:
        foreign = [n for n in present if n != MANIFEST and n not in doc["files"]]
        if not foreign:
            return "same"
        why = f"holds files that are not this run's ({_some(foreign)})"
    if not overwrite:
        raise _refusal(dest, why)
    return "replace"


def _lock(folder: Path) -> int | None:
    """Hold an exclusive lock on ``folder`` (a run's partial folder) while it is written, so
    that :func:`remove_stale_partials` tells a live run's folder from a killed one's (the
    lock dies with the process). ``None`` where there are no advisory locks."""
    if fcntl is None:  # pragma: no cover - Windows
        return None
    fd = os.open(folder, os.O_RDONLY)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:  # pragma: no cover - a filesystem without locks: nothing is removed
        os.close(fd)
        return None
    return fd


def _unlock(fd: int | None) -> None:
    if fd is not None:
        os.close(fd)


def remove_stale_partials(parent: str | Path, name: str) -> list[Path]:
    """Remove the partial folders (``.NAME.partial-XXXXXXXX``) that killed runs of the output
    folder ``name`` left in ``parent``; returns those removed.

    Only folders of exactly that naming are considered, and only those no live run holds
    the lock of (:class:`OutputFolder` locks its partial folder while it writes it) and that
    hold no manifest (a finished run that could not be moved into place is kept). Where the
    platform has no advisory locks (Windows) nothing is removed.
    """
    if fcntl is None:  # pragma: no cover - Windows
        return []
    pattern = re.compile(rf"\.{re.escape(name)}{re.escape(_PARTIAL_MARK)}[A-Za-z0-9_]{{8}}")
    removed = []
    try:
        entries = list(os.scandir(parent))
    except OSError:
        return []
    for entry in entries:
        if not pattern.fullmatch(entry.name) or not entry.is_dir(follow_symlinks=False) \
                or os.path.lexists(os.path.join(entry.path, MANIFEST)):
            continue
        try:  # a folder just created is not yet locked: left to its run
            if time.time() - entry.stat(follow_symlinks=False).st_mtime < _STALE_AFTER:
                continue
        except OSError:
            continue
        try:
            fd = os.open(entry.path, os.O_RDONLY)
        except OSError:
            continue
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            continue  # a run in progress
        else:
            shutil.rmtree(entry.path, ignore_errors=True)
            removed.append(Path(entry.path))
        finally:
            os.close(fd)
    return removed


@dataclass(frozen=True)
class Stage:
    """The hidden folder a run is written into before it is moved into place.

    Attributes
    ----------
    path
        The staging folder: write every file of the run here.
    final
        Where the folder will be once the run is complete.
    """

    path: Path
    final: Path

    def __truediv__(self, name: str) -> Path:
        return self.path / name


class OutputFolder:
    """A destination folder for one whole run, checked before the work and replaced whole.

    Parameters
    ----------
    path
        The destination folder (created with its parents when the run is complete).
    kind
        The command, e.g. ``"simulate"``; recorded in the manifest.
    spec
        Everything that determines the run (the command's arguments); recorded in the manifest
        and compared with an existing folder's.
    seed
        The run's seed, for the manifest.
    overwrite
        Replace an existing folder that holds another run's files (whole).
    needs
        ``(module, purpose, install hint)`` of optional writer dependencies.

    Raises
    ------
    OutputError
        When the destination holds another run's files (and ``overwrite`` is false), cannot
        be written, or a dependency in ``needs`` is missing: all before any work.

    Examples
    --------
    >>> folder = OutputFolder(out, "simulate", spec)      # doctest: +SKIP
    >>> result = long_computation()                       # doctest: +SKIP
    >>> with folder.write() as stage:                     # doctest: +SKIP
    ...     write_csv(stage / "impacts.csv", result)
    """

    def __init__(self, path: str | Path, kind: str, spec: Mapping[str, Any], *,
                 seed: Any = None, overwrite: bool = False,
                 needs: Sequence[tuple[str, str, str]] = ()) -> None:
        if not isinstance(overwrite, bool):
            raise ProblemError("overwrite", overwrite, "must be True or False")
        self.path = Path(path)
        self.kind = kind
        self.spec = canonical(dict(spec))
        self.seed = seed
        self.overwrite = overwrite
        for module, purpose, install in needs:
            require_module(module, purpose, install)
        self.verdict = _verdict(self.path, kind, self.spec, overwrite)
        check_writable(self.path.parent if self.path.exists() and self.verdict != "in_place"
                       else self.path)

    @contextlib.contextmanager
    def write(self) -> Iterator[Stage]:
        """Yield a :class:`Stage`; when the block ends normally, write the manifest and move
        the stage into place (replacing the destination whole). On an exception the stage is
        removed and the destination is untouched; ``OSError`` becomes ``OutputError``."""
        # beside the destination, so that it can be moved into place; inside it when the
        # destination is the current (or home) directory, which is never moved
        parent = self.path if self.verdict == "in_place" else self.path.parent
        try:
            parent.mkdir(parents=True, exist_ok=True)
            remove_stale_partials(parent, self.path.name)
            tmp = Path(tempfile.mkdtemp(prefix=f".{self.path.name}{_PARTIAL_MARK}", dir=parent))
            os.chmod(tmp, 0o777 & ~_umask())  # mkdtemp makes it private (0700)
            lock = _lock(tmp)
        except OSError as e:
            raise _io_error("output folder", self.path, e) from None
        stage = Stage(path=tmp, final=self.path)
        try:
            yield stage
            files = file_hashes(tmp)
            write_manifest(tmp, self.kind, self.spec, seed=self.seed, files=files)
            for name in files:
                _fsync_file(tmp / name)
        except OSError as e:
            shutil.rmtree(tmp, ignore_errors=True)
            _unlock(lock)
            if isinstance(e, OutputError):
                raise
            raise _io_error("output folder", self.path, e) from None
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            _unlock(lock)
            raise
        try:
            self._commit(tmp)
        finally:
            _unlock(lock)

    def _commit(self, tmp: Path) -> None:
        try:  # the destination may have changed while the run was in progress
            verdict = _verdict(self.path, self.kind, self.spec, self.overwrite)
        except OutputError as e:
            raise OutputError(f"{e}; the finished run is kept in {tmp}") from None
        if verdict == "in_place":
            self._move_into(tmp)
            return
        old = None
        try:
            if self.path.exists() or self.path.is_symlink():
                old = Path(tempfile.mkdtemp(prefix=f".{self.path.name}.old-", dir=tmp.parent))
                os.rename(self.path, old / "previous")
            os.rename(tmp, self.path)
        except OSError as e:
            if old is not None and (old / "previous").exists() and not self.path.exists():
                os.rename(old / "previous", self.path)  # put the previous run back
            raise OutputError(f"cannot move the finished run into {self.path}: "
                              f"{e.strerror or e}; it is kept in {tmp}") from None
        _fsync_dir(self.path.parent)
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)
        log.info("wrote %s", self.path)

    def _move_into(self, tmp: Path) -> None:
        """Move the files into the (empty) destination one by one, the manifest last: a
        folder cut short holds no manifest, so the guard refuses to mix it with a later run."""
        try:
            names = sorted(p.name for p in tmp.iterdir() if p.name != MANIFEST) + [MANIFEST]
            for name in names:
                os.rename(tmp / name, self.path / name)
            tmp.rmdir()
        except OSError as e:
            raise OutputError(f"cannot move the finished run into {self.path}: "
                              f"{e.strerror or e}; what is left is in {tmp}") from None
        _fsync_dir(self.path)
        log.info("wrote %s", self.path)


# --------------------------------------------------------------------------------------------
# Stores written in place (sweeps)
# --------------------------------------------------------------------------------------------


def _is_temp(name: str) -> bool:
    return _TMP_MARK in name and name.startswith(".")


def _symlinks(folder: Path) -> list[str]:
    """The symbolic links under ``folder`` (not followed), as relative POSIX paths."""
    if not folder.is_dir():
        return []
    out = []
    for root, dirs, files in os.walk(folder, followlinks=False):
        for n in (*dirs, *files):
            if os.path.islink(os.path.join(root, n)):
                out.append(Path(root, n).relative_to(folder).as_posix())
    return sorted(out)


def open_store(path: str | Path, kind: str, record: Mapping[str, Any], *,
               overwrite: bool = False, allowed: Callable[[str], bool] = lambda n: True,
               record_name: str = "spec.json") -> str:
    """Check (before any work) and prepare a folder that is written run by run and resumed.

    The folder's ``record_name`` holds ``record`` (what determines every result in the
    store); it is written once, when the store is created, and never rewritten.

    Parameters
    ----------
    path
        The store folder.
    kind
        Its kind (``"sweep"``), stored in the record.
    record
        Everything that determines the store's results.
    overwrite
        Replace a folder that is not this store (whole) instead of refusing it.
    allowed
        Which relative paths (POSIX) belong to a store of this kind.
    record_name
        The record's file name.

    Returns
    -------
    str
        ``"new"`` (created, or replaced with ``overwrite``) or ``"resume"`` (the same
        record: the results there are this store's).

    Raises
    ------
    OutputError
        The folder holds another store or other files (and ``overwrite`` is false), or
        cannot be written.
    """
    if not isinstance(overwrite, bool):
        raise ProblemError("overwrite", overwrite, "must be True or False")
    dest = Path(path)
    doc = {"format": f"ocbounce-{kind}-store/1", "kind": kind, **canonical(dict(record))}
    if dest.exists() and not dest.is_dir():
        raise OutputError(f"output folder {dest} is a file, not a folder; choose another path")
    present = [n for n in _listing(dest) if not _is_temp(Path(n).name)] \
        if dest.is_dir() else []
    links = _symlinks(dest)
    present = sorted(set(present) | set(links))
    state = "new"
    why = None
    if links:  # every write goes through the folder: none may leave it
        why = (f"holds symbolic links ({_some(links)}): a run stored there would be written "
               "outside the folder")
    elif present:
        try:
            old = json.loads((dest / record_name).read_text(encoding="utf-8"))
        except (OSError, ValueError, RecursionError):
            old = None
        if not isinstance(old, dict) or old.get("format") != doc["format"]:
            why = (f"holds files that are not a {kind} store of this version "
                   f"({_some(present)})")
        elif not _same(old, doc):
            diff = [d.removeprefix("spec.") for d in _differences(old, doc)]
            why = (f"holds a {kind} of a different spec (it differs in {', '.join(diff)}; "
                   "spec.json there says what it was); its results would be mixed with "
                   "this one's")
        else:
            foreign = [n for n in present if not allowed(n)]
            if foreign:
                why = f"holds files that are not this {kind}'s ({_some(foreign)})"
            else:
                state = "resume"
    if why is not None:
        if not overwrite:
            raise _refusal(dest, why)
        if _protected(dest):
            raise OutputError(f"refusing to replace {dest} (the current, home or root "
                              "directory, or a parent of the current one) even with "
                              "overwrite; choose a dedicated output folder")
    check_writable(dest)
    if state == "resume":
        for p in dest.rglob(f".*{_TMP_MARK}*"):  # leftovers of writes that were killed
            p.unlink(missing_ok=True)
        return state
    try:
        if present:
            old_dir = Path(tempfile.mkdtemp(prefix=f".{dest.name}.old-", dir=dest.parent))
            os.rename(dest, old_dir / "previous")
            shutil.rmtree(old_dir, ignore_errors=True)
        dest.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise _io_error("output folder", dest, e) from None
    write_json(dest / record_name, doc)
    return "new"
