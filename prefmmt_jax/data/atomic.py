"""Atomic file writes: write to a temporary file in the target's folder, then `os.replace`.

A killed or failed write leaves at most a hidden `.<name>.*.tmp` file, never a file under the
final name that looks complete. Files and folders get the permissions the user's umask gives a
plain `open()` / `mkdir()` (tempfile would make them 0600 / 0700, unreadable to a shared group).
A folder that cannot be written (read-only, full, not a folder) raises one `PrefMMTInputError`
naming the path instead of an OS traceback.
"""
from __future__ import annotations

import contextlib
import errno
import os
import re
import shutil
import tempfile
from typing import Iterator

from prefmmt_jax.errors import PrefMMTInputError

# OS errors that mean "this output location cannot take the write" (not a bug in the caller).
_OUTPUT_ERRNOS = {errno.EACCES, errno.EPERM, errno.EROFS, errno.ENOSPC, errno.EDQUOT,
                  errno.ENOTDIR, errno.EEXIST, errno.EISDIR, errno.EFBIG}


def current_umask() -> int:
    """The process umask, read without changing it where Linux exposes it."""
    try:
        with open("/proc/self/status", encoding="ascii") as handle:
            found = re.search(r"^Umask:\s*([0-7]+)", handle.read(), re.MULTILINE)
        if found:
            return int(found.group(1), 8)
    except OSError:
        pass
    mask = os.umask(0o022)  # elsewhere: read by setting and restoring it
    os.umask(mask)
    return mask


def output_error(path: str | os.PathLike, exc: OSError, field: str | None = None) -> PrefMMTInputError:
    """The short error for an output location that refused a write."""
    reason = exc.strerror or type(exc).__name__
    return PrefMMTInputError(f"cannot write here ({reason})", file=os.fspath(path), field=field,
                             expected="a writable folder with free space")


@contextlib.contextmanager
def output_errors(path: str | os.PathLike, field: str | None = None) -> Iterator[None]:
    """Turn an OS error of a refused write (read-only, full, not a folder) into PrefMMTInputError."""
    try:
        yield
    except OSError as exc:
        if exc.errno in _OUTPUT_ERRNOS:
            raise output_error(getattr(exc, "filename", None) or path, exc, field) from exc
        raise


def make_dirs(path: str | os.PathLike, field: str | None = None) -> str:
    """`os.makedirs(path, exist_ok=True)`, with a short error naming the path when it cannot be."""
    path = os.fspath(path)
    if os.path.exists(path) and not os.path.isdir(path):
        raise PrefMMTInputError("exists and is not a folder", file=path, field=field,
                                expected="a folder (or a path that can be created)")
    with output_errors(path, field):
        os.makedirs(path, exist_ok=True)
    return path


def temp_dir(parent: str | os.PathLike, prefix: str) -> str:
    """A fresh hidden folder in `parent` (for building a folder before a rename), umask permissions."""
    parent = make_dirs(parent)
    with output_errors(parent):
        path = tempfile.mkdtemp(dir=parent, prefix=prefix)
        os.chmod(path, 0o777 & ~current_umask())
    return path


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike) -> Iterator[str]:
    """Yield a temporary path next to `path`; on success fsync it and move it onto `path`.

    On any exception the temporary file is removed and `path` is left untouched.
    """
    path = os.fspath(path)
    folder = make_dirs(os.path.dirname(os.path.abspath(path)))
    with output_errors(folder):
        fd, tmp = tempfile.mkstemp(dir=folder, prefix="." + os.path.basename(path) + ".", suffix=".tmp")
        os.close(fd)
    try:
        with output_errors(path):
            yield tmp
            with open(tmp, "rb+") as handle:  # flush the data to disk before the rename
                os.fsync(handle.fileno())
            os.chmod(tmp, 0o666 & ~current_umask())
            os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.remove(tmp)
        raise


def atomic_write_bytes(path: str | os.PathLike, payload: bytes) -> None:
    """Write `payload` to `path` atomically."""
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as handle:
            handle.write(payload)


def replace_dir(src: str | os.PathLike, dst: str | os.PathLike) -> None:
    """Move the complete folder `src` onto `dst`, replacing an old copy, with no half state under
    `dst` (the old copy is moved aside first and removed after the swap)."""
    src, dst = os.fspath(src), os.fspath(dst)
    old = None
    with output_errors(dst):
        if os.path.exists(dst):
            old = src + ".old"
            os.replace(dst, old)
        os.replace(src, dst)
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)
