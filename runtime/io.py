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
    try:  # writable? (tried, not asked: os.access says yes to root on a read-only file system)
        fd, probe = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".probe", dir=path.parent)
        os.close(fd)
        os.unlink(probe)
    except OSError as exc:
        raise ValueError(f"{what} {path}: the folder {path.parent} cannot be written ({exc.strerror})") from None
    return path


def atomic_write(path, write, text: bool = False) -> Path:
    """Call ``write(f)`` on a temporary file beside ``path``, then rename it to ``path``; returns ``path``."""
    path = Path(path)
    try:
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".part", dir=path.parent)
    except OSError as exc:
        raise OSError(exc.errno, f"cannot write {path} ({exc.strerror})") from None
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


_CHECKSUM = "_sha256"


def array_digest(arrays: dict) -> str:
    """SHA-256 over the arrays' names, dtypes, shapes and bytes, in name order."""
    import hashlib

    import numpy as np

    h = hashlib.sha256()
    for name in sorted(arrays):
        a = np.ascontiguousarray(arrays[name])
        h.update(f"{name}|{a.dtype.str}|{a.shape}|".encode())
        h.update(a.tobytes())
    return h.hexdigest()


def save_checked_npz(path, **arrays) -> Path:
    """Write ``arrays`` to ``path`` (an ``.npz``) atomically, with a checksum :func:`load_checked_npz` verifies."""
    import numpy as np

    arrays = {k: np.asarray(v) for k, v in arrays.items()}
    digest = np.array(array_digest(arrays))
    return atomic_write(path, lambda f: np.savez(f, **arrays, **{_CHECKSUM: digest}))


def load_checked_npz(path, what: str = "file") -> dict:
    """The arrays :func:`save_checked_npz` wrote, after checking them against their checksum.

    Raises :class:`~myoforge.runtime.errors.DamagedFileError` naming ``path`` for a file that is cut short,
    not an ``.npz``, holds objects, lacks its checksum or no longer matches it."""
    import zipfile

    import numpy as np

    from .errors import DamagedFileError

    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
    except (OSError, ValueError, EOFError, KeyError, zipfile.BadZipFile, zipfile.LargeZipFile) as e:
        # ValueError: object arrays (allow_pickle is off) or not an .npz; EOFError: an empty file
        raise DamagedFileError(f"{path}: the {what} cannot be read ({type(e).__name__}: cut short, or not a "
                               "file myoforge wrote)") from None
    stored = arrays.pop(_CHECKSUM, None)
    if stored is None:
        raise DamagedFileError(f"{path}: the {what} has no checksum (not written by this version of myoforge)")
    if str(stored) != array_digest(arrays):
        raise DamagedFileError(f"{path}: the {what}'s contents do not match its checksum (changed on disk)")
    return arrays


def regular_file(path, what: str = "file") -> Path:
    """``path`` if it is a regular file, else a ValueError naming it: a FIFO, a device or a folder read as a
    file would hang the reader or fail deep inside a library."""
    import stat

    path = Path(path)
    try:
        mode = os.stat(path).st_mode
    except OSError as exc:
        raise ValueError(f"{what} {path}: cannot read ({exc.strerror})") from None
    if not stat.S_ISREG(mode):
        kind = "a folder" if stat.S_ISDIR(mode) else "a FIFO" if stat.S_ISFIFO(mode) else "not a regular file"
        raise ValueError(f"{what} {path}: is {kind}; give a regular file")
    return path
