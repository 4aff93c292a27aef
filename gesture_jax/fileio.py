"""Atomic file output: write to a temporary name in the same folder, then rename.

An interrupted write never leaves a file that looks complete, and an existing file is only
replaced once the new one is fully on disk.
"""

from __future__ import annotations

import contextlib
import json
import os
import re
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np


def default_file_mode() -> int:
    """``0o666`` less the process umask (what ``open(path, "w")`` gives a new file)."""
    umask = os.umask(0o022)
    os.umask(umask)
    return 0o666 & ~umask


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; on success it is fsynced and renamed to ``path``.

    On any exception the temporary file is removed and ``path`` is left untouched.
    The temporary name keeps the suffix (e.g. ``.mp4``) so tools that sniff it still work.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(
        prefix=f".{path.stem}.", suffix=f".tmp{path.suffix}", dir=path.parent
    )
    try:  # mkstemp makes the file 0600: give the result the mode a plain open() would have
        os.fchmod(fd, default_file_mode())
    finally:
        os.close(fd)
    tmp = Path(tmp)
    try:
        yield tmp
        with open(tmp, "rb+") as f:
            os.fsync(f.fileno())
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


# atomic_path's temporary names: "." + stem + "." + mkstemp's 8 random characters + ".tmp" + suffix
_TEMPORARY = re.compile(r"\..*\.[a-z0-9_]{8}\.tmp(\.[^.]*)?")


def is_temporary_name(name: str) -> bool:
    """Whether a file name is one of :func:`atomic_path`'s temporaries."""
    return _TEMPORARY.fullmatch(name) is not None


def remove_stale_temporaries(root: str | os.PathLike, skip: tuple[str, ...] = ()) -> list[Path]:
    """Delete the temporaries :func:`atomic_path` leaves when its process is killed mid-write, in
    ``root`` and below (except folders named in ``skip``); returns what was removed.

    Only for a folder no other process is writing into: a live writer's temporary looks the same.
    """
    removed = []
    for folder, subdirs, files in os.walk(root):
        subdirs[:] = [d for d in subdirs if d not in skip]
        for name in files:
            if is_temporary_name(name):
                path = Path(folder) / name
                path.unlink(missing_ok=True)
                removed.append(path)
    return removed


def write_text(path: str | os.PathLike, text: str) -> None:
    """Atomically write a text file."""
    with atomic_path(path) as tmp:
        tmp.write_text(text)


def write_json(path: str | os.PathLike, obj: Any) -> None:
    """Atomically write ``obj`` as indented JSON."""
    write_text(path, json.dumps(obj, indent=2, sort_keys=False) + "\n")


def write_npy(path: str | os.PathLike, array: np.ndarray) -> None:
    """Atomically write one array as ``.npy`` (never pickled)."""
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as f:
            np.save(f, np.asarray(array), allow_pickle=False)


def read_npy(path: str | os.PathLike) -> np.ndarray:
    """Read a ``.npy`` file written by anyone, refusing pickled objects."""
    return np.load(path, allow_pickle=False)
