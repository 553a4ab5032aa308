"""An exclusive lock for files that several processes update (results, build manifests).

`file_lock(path)` holds `fcntl.flock` on the sidecar `<path>.lock` for the block, so a
read-modify-write of `path` by one process never interleaves with another's. The lock is advisory
(every writer of this package takes it), released by the kernel if the holder dies, and works on
local filesystems and on NFS (Linux maps flock to NFS byte-range locks).
"""
from __future__ import annotations

import contextlib
import fcntl
import os
from typing import Callable, Iterator, Optional

from prefmmt_jax.data.atomic import make_dirs, output_errors

LOCK_SUFFIX = ".lock"


def lock_path(path: str | os.PathLike) -> str:
    return os.fspath(path) + LOCK_SUFFIX


@contextlib.contextmanager
def file_lock(path: str | os.PathLike, on_wait: Optional[Callable[[], None]] = None) -> Iterator[None]:
    """Hold the exclusive lock of `path` (blocks until the other holders are done). `on_wait()` is
    called once if another holder has it, before blocking (to say what is being waited for)."""
    target = lock_path(path)
    make_dirs(os.path.dirname(os.path.abspath(target)))
    with output_errors(target):
        fd = os.open(target, os.O_RDWR | os.O_CREAT, 0o666)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            if on_wait is not None:
                on_wait()
            fcntl.flock(fd, fcntl.LOCK_EX)
        yield
    finally:
        os.close(fd)  # closing the descriptor releases the lock
