"""Atomic output: a temporary file in the destination's folder, then one rename.

A reader never sees a half-written file, and an interrupted run leaves the old file intact.
"""

from __future__ import annotations

import math
import os
import tempfile
from pathlib import Path

import numpy as np


def read_user_file(path: str | Path, kind: str, suffix: str) -> str:
    """The text of a file the user named (UTF-8, a BOM allowed), every failure a one-line
    ValueError naming the file and the fix; ``kind`` is e.g. "robot", ``suffix`` ".toml"."""
    path = Path(path)
    try:
        return path.read_bytes().decode("utf-8-sig")
    except ValueError as err:  # an embedded NUL in the path, or bytes that are not UTF-8
        if isinstance(err, UnicodeDecodeError):
            raise ValueError(f"{path}: not a text file; give a {kind} {suffix} file") from None
        raise ValueError(f"{path!r}: not a valid file path") from None
    except FileNotFoundError:
        raise ValueError(f"{path}: {kind} file not found; check the path") from None
    except IsADirectoryError:
        raise ValueError(f"{path}: is a directory; give a {kind} {suffix} file") from None
    except OSError as err:
        raise ValueError(f"{path}: cannot read {kind} file ({err.strerror})") from None


def _umask() -> int:
    """The process's file-creation mask (read by setting it and putting it back)."""
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def _output_mode(path: Path) -> int:
    """The permissions the written file gets: those of the file it replaces, else what
    ``open()`` would give a new file (0o666 less the umask). A temporary file from
    `tempfile.mkstemp` is private (0o600), which would leave every output unreadable to
    anyone else (a web server showing the HTML report, a colleague's account)."""
    try:
        return path.stat().st_mode & 0o7777
    except OSError:
        return 0o666 & ~_umask()


def write_bytes_atomic(path: str | Path, data: bytes) -> None:
    path = Path(path)
    folder = path.parent if str(path.parent) else Path(".")
    if not folder.is_dir():
        raise ValueError(f"{path}: folder {folder} does not exist; create it first")
    mode = _output_mode(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=folder)
    try:
        with os.fdopen(fd, "wb") as handle:
            handle.write(data)
            handle.flush()
            os.fchmod(handle.fileno(), mode)
            os.fsync(handle.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def write_text_atomic(path: str | Path, text: str) -> None:
    write_bytes_atomic(path, text.encode("utf-8"))


def json_safe(value):
    """NaN and inf become null, NumPy scalars and arrays plain Python, so the JSON is
    standard."""
    if isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, np.ndarray):
        value = value.tolist()
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {str(k): json_safe(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [json_safe(v) for v in value]
    return value
