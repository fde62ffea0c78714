"""Atomic file writes: a reader sees the old file or the new one, never half of one.

The temporary file is created next to the target (same filesystem, so the rename is atomic)
and is given the permissions an ordinary `open(path, "w")` would have (0666 less the umask),
not mkstemp's 0600: datasets and runs are often shared between users or containers.
"""

from __future__ import annotations

import json
import os
import tempfile
from typing import Any, Optional


def _umask() -> int:
    m = os.umask(0)
    os.umask(m)
    return m


def atomic_write_text(path: str, text: str, fsync: bool = False) -> None:
    d = os.path.dirname(os.path.abspath(path))
    os.makedirs(d, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=".tmp-", suffix=os.path.splitext(path)[1], dir=d)
    try:
        os.fchmod(fd, 0o666 & ~_umask())
        with os.fdopen(fd, "w") as f:
            f.write(text)
            if fsync:
                f.flush()
                os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def atomic_write_json(path: str, obj: Any, indent: Optional[int] = None, fsync: bool = False,
                      newline: bool = False) -> None:
    atomic_write_text(path, json.dumps(obj, indent=indent) + ("\n" if newline else ""), fsync=fsync)
