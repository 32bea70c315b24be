"""Writing results so that an interrupted write never destroys a good file.

Every result file is written to a temporary file in the same folder, flushed
to disk, then renamed over the target (``os.replace`` is atomic on POSIX): a
Ctrl-C, a crash or a full disk leaves the previous file as it was, never a
CSV cut mid-line or an ``.npz`` that ``np.load`` cannot read.
"""
from __future__ import annotations

import io
import os
import tempfile
from pathlib import Path


def checked_target(path, suffixes=(".npz",), what: str = "--save") -> Path:
    """``path`` as a file we may write: not a folder, in an existing folder, with one of ``suffixes``."""
    path = Path(path)
    if path.is_dir():
        raise ValueError(f"{what} {path}: is a folder; give a file name ending in {' or '.join(suffixes)}")
    if path.suffix.lower() not in suffixes:
        raise ValueError(f"{what} {path}: the file name must end in {' or '.join(suffixes)} (it decides the format)")
    if not path.parent.is_dir():
        raise ValueError(f"{what} {path}: the folder {path.parent} does not exist")
    return path


def atomic_write(path, write, text: bool = False) -> Path:
    """Call ``write(f)`` on a temporary file beside ``path``, then rename it to ``path``; returns ``path``."""
    path = Path(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".part", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as raw:
            if text:
                f = io.TextIOWrapper(raw, encoding="utf-8", newline="")
                write(f)
                f.flush()
                f.detach()
            else:
                write(raw)
            raw.flush()
            os.fsync(raw.fileno())
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        raise
    return path
