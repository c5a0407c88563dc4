"""Files that prove their content: the content hash of an array and a strict ``.npz`` reader.

A saved solution (:mod:`ocbounce.results.solution_io`) records the SHA-256 of every array it
holds (:func:`array_sha256`: the dtype, the shape and the bytes); a trial folder
(:mod:`ocbounce.results.trial`) records the SHA-256 of every file in its manifest. The loaders
read through :func:`read_npz`, which never unpickles, never allocates more than the file
holds, and turns every way a file can be damaged (empty, truncated, not a ZIP archive, a bad
CRC, an object array, a header that lies about its size) into
:class:`~ocbounce.errors.OutputError` naming the file.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import struct
import zipfile
import zlib
from pathlib import Path
from typing import Any

import numpy as np

from ocbounce.errors import OutputError

__all__ = ["array_sha256", "read_npz", "read_json", "READ_ERRORS", "BYPASS"]

READ_ERRORS = (OSError, EOFError, ValueError, KeyError, TypeError, IndexError,
               AttributeError, zipfile.BadZipFile, zlib.error, struct.error,
               NotImplementedError, RuntimeError, OverflowError, MemoryError,
               UnicodeDecodeError)
"""What reading or decoding a damaged file can raise (turned into ``OutputError``)."""

BYPASS = "pass verify=False to load it without this check"
"""How a user loads a file whose hashes cannot be checked (named by every refusal)."""

_NUMERIC_KINDS = "biufc"


def array_sha256(a: np.ndarray) -> str:
    """SHA-256 of an array's content: its dtype, its shape and its bytes (C order)."""
    a = np.asarray(a)
    h = hashlib.sha256(f"{a.dtype.str}|{list(a.shape)}|".encode())
    h.update(np.ascontiguousarray(a).tobytes())
    return h.hexdigest()


def _read_member(zf: zipfile.ZipFile, info: zipfile.ZipInfo, path: Path) -> np.ndarray:
    """One ``.npy`` member, its header checked against the member's size before reading."""
    with zf.open(info) as fh:
        version = np.lib.format.read_magic(fh)
        if version == (1, 0):
            shape, fortran, dtype = np.lib.format.read_array_header_1_0(fh)
        elif version in ((2, 0), (3, 0)):
            shape, fortran, dtype = np.lib.format.read_array_header_2_0(fh)
        else:
            raise ValueError(f"unknown .npy version {version}")
        if dtype.hasobject or dtype.kind not in _NUMERIC_KINDS + "SU":
            raise OutputError(f"{path}: array {info.filename[:-4]!r} has dtype {dtype} (object "
                              "or structured arrays are never loaded: they would need "
                              "unpickling); the file was not written by ocbounce")
        count = math.prod(int(n) for n in shape)  # Python ints: no overflow
        if count < 0 or count * dtype.itemsize > info.file_size:
            raise ValueError(f"header declares {shape} of {dtype}, more than the member holds")
        data = fh.read(count * dtype.itemsize)
        if len(data) != count * dtype.itemsize or fh.read(1):
            raise ValueError("the member's size does not match its header")
    a = np.frombuffer(data, dtype=dtype, count=count)
    if fortran:
        return a.reshape(shape[::-1]).T.copy(order="K")
    return a.reshape(shape).copy()


def read_npz(path: str | os.PathLike, what: str) -> dict[str, np.ndarray]:
    """Every array of the ``.npz`` file ``path``, by name; ``what`` names the file's kind in
    errors (e.g. ``"saved CycleSolution"``).

    Nothing is unpickled: an object array is refused, and so is a file that is not a ZIP
    archive of ``.npy`` members.

    Raises
    ------
    OutputError
        The file is missing, empty, truncated, not an ``.npz`` file, fails its CRC, or holds
        an object array.
    """
    p = Path(path)
    try:
        size = p.stat().st_size
    except OSError as e:
        raise OutputError(f"cannot read {p}: {e.strerror or e}") from None
    if size == 0:
        raise OutputError(f"{p} is empty (0 bytes): not a {what}")
    try:
        with zipfile.ZipFile(p) as zf:
            out = {}
            for info in zf.infolist():
                if not info.filename.endswith(".npy"):
                    raise ValueError(f"member {info.filename!r} is not an .npy array")
                out[info.filename[:-4]] = _read_member(zf, info, p)
            return out
    except OutputError:
        raise
    except Exception as e:  # noqa: BLE001 - whatever the parsers raise on a damaged file
        # (zipfile, zlib, numpy's header parser: SyntaxError, tokenize.TokenError, ...)
        raise OutputError(f"{p} is not a readable {what} (damaged, truncated or another kind "
                          f"of file: {type(e).__name__}: {_short(e)})") from None


def read_json(data: bytes | str, where: str) -> Any:
    """A JSON document; a damaged, non-UTF-8 or too deeply nested one is ``OutputError``."""
    try:
        text = data.decode("utf-8") if isinstance(data, bytes) else data
        return json.loads(text)
    except RecursionError:
        raise OutputError(f"{where}: its JSON is nested too deeply to be read (damaged or not "
                          "written by ocbounce)") from None
    except (ValueError, UnicodeDecodeError) as e:
        raise OutputError(f"{where}: not valid JSON ({_short(e)})") from None


def _short(e: BaseException) -> str:
    text = str(e).replace("allow_pickle", "pickling")
    return text if len(text) <= 160 else text[:157] + "..."
