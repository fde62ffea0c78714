"""Atomic file writes: a reader sees the old file or the new one, never half of one. The only
place files and directories are written whole-or-not-at-all (text, JSON, bytes, arrays,
directories), and where the caches live (`cache_root`).

The temporary file is created next to the target (same filesystem, so the rename is atomic)
and is given the permissions an ordinary `open(path, "w")` would have (0666 less the umask),
not mkstemp's 0600: datasets and runs are often shared between users or containers.
"""

from __future__ import annotations

import contextlib
import io
import json
import os
import shutil
import tempfile
from typing import Any, Optional

import numpy as np


def _umask() -> int:
    m = os.umask(0)
    os.umask(m)
    return m


def atomic_write_text(path: str, text: str, fsync: bool = False) -> None:
    """`text` (UTF-8) into `path`, whole or not at all (fsync: to the disk before the rename)."""
    atomic_write_bytes(path, text.encode("utf-8"), fsync=fsync)


def atomic_write_json(path: str, obj: Any, indent: Optional[int] = None, fsync: bool = False,
                      newline: bool = False) -> None:
    atomic_write_text(path, json.dumps(obj, indent=indent) + ("\n" if newline else ""), fsync=fsync)


def atomic_write_bytes(path: str, data: bytes, fsync: bool = False) -> None:
    """`data` into `path`, whole or not at all: a temporary file beside it, renamed over it."""
    d = os.path.dirname(os.path.abspath(path))
    os.makedirs(d, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=".tmp-", suffix=os.path.splitext(path)[1], dir=d)
    try:
        os.fchmod(fd, 0o666 & ~_umask())
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            if fsync:
                f.flush()
                os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def atomic_save_npy(path: str, arr, fsync: bool = False) -> None:
    """An array as a .npy file, whole or not at all (no pickles)."""


    buf = io.BytesIO()
    np.save(buf, np.asarray(arr), allow_pickle=False)
    atomic_write_bytes(path, buf.getvalue(), fsync=fsync)


def atomic_savez(path: str, **arrays) -> None:
    """Arrays as one .npz file, whole or not at all."""


    buf = io.BytesIO()
    np.savez(buf, **arrays)
    atomic_write_bytes(path, buf.getvalue())


@contextlib.contextmanager
def atomic_file(path: str):
    """A temporary path beside `path` (same extension), for writers that want a file name
    (imageio, matplotlib): renamed to `path` when the block ends, removed on an exception."""
    d = os.path.dirname(os.path.abspath(path))
    os.makedirs(d, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=".tmp-", suffix=os.path.splitext(path)[1], dir=d)
    os.close(fd)
    os.chmod(tmp, 0o666 & ~_umask())
    try:
        yield tmp
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


@contextlib.contextmanager
def atomic_dir(path: str, keep_existing: bool = False, tmp_prefix: Optional[str] = None):
    """Build a directory under a temporary name beside `path` (yielded), then rename it into
    place, so that a reader finds the old directory or the new one, never a half-written one.
    An existing `path` is replaced (renamed aside first, then removed; a crash between the two
    renames leaves `path.old*` beside it and no `path`), or, with `keep_existing`, kept: a
    directory another process finished first wins and ours is dropped. On an exception the
    temporary directory is removed and `path` is left as it was. `tmp_prefix`: the temporary
    name's start (default `NAME.tmp-`), for readers that skip such names."""
    path = os.path.abspath(path)
    os.makedirs(os.path.dirname(path), exist_ok=True)
    tmp = tempfile.mkdtemp(prefix=tmp_prefix or os.path.basename(path) + ".tmp-", dir=os.path.dirname(path))
    os.chmod(tmp, 0o777 & ~_umask())
    try:
        yield tmp
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    replace_dir(tmp, path, keep_existing)


def replace_dir(src: str, dst: str, keep_existing: bool = False) -> None:
    """Rename the finished directory `src` to `dst` (`atomic_dir`'s last step, for writers that
    must build under a name they agree on, as the processes of a collective orbax save do)."""
    if os.path.exists(dst):
        if keep_existing:
            shutil.rmtree(src, ignore_errors=True)
            return
        old = tempfile.mkdtemp(prefix=os.path.basename(dst) + ".old-", dir=os.path.dirname(os.path.abspath(dst)))
        os.rmdir(old)
        os.replace(dst, old)
        os.replace(src, dst)
        shutil.rmtree(old, ignore_errors=True)
    else:
        os.replace(src, dst)


def cache_root() -> str:
    """Where ecot_jax keeps what it can make again: $ECOT_CACHE, default ~/.cache/ecot_jax
    (the built-in dataset, the compilation cache)."""
    return os.path.expanduser(os.environ.get("ECOT_CACHE", "~/.cache/ecot_jax"))
