"""Atomic file writes: a reader (or a rerun after kill -9) sees the old file or the new one,
never half of one. Every writer of the project goes through here.

Each write goes to a hidden temporary file in the target's directory (`.<name>.<pid>.tmp...`,
which `remove_temporaries` cleans up), is flushed to disk, and is renamed over the target.
"""

from __future__ import annotations

import contextlib
import json
import os
from pathlib import Path

import numpy as np


def temporary_path(path: str | os.PathLike) -> Path:
    """A hidden temporary name beside `path` that keeps its suffix (tools pick the format by
    it): `.<stem>.<pid>.tmp<suffix>`."""
    path = Path(path)
    return path.with_name(f".{path.stem}.{os.getpid()}.tmp{path.suffix}")


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike):
    """Yields a temporary path to write; on success it is renamed over `path` (on error it is
    removed and `path` is left as it was)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = temporary_path(path)
    try:
        yield tmp
        if tmp.exists():
            fsync_path(tmp)
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def write_bytes(path, data: bytes) -> None:
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)


def write_text(path, text: str) -> None:
    write_bytes(path, text.encode())


def write_json(path, data, *, indent: int = 1, sort_keys: bool = False) -> None:
    write_text(path, json.dumps(data, indent=indent, sort_keys=sort_keys) + "\n")


def write_lines(path, lines) -> None:
    write_text(path, "".join(f"{line}\n" for line in lines))


def save_npy(path, array: np.ndarray) -> None:
    """np.save without pickle, atomically."""
    with atomic_path(path) as tmp, open(tmp, "wb") as f:
        np.save(f, np.asarray(array), allow_pickle=False)


def save_figure(fig, path, **kwargs) -> None:
    """A matplotlib figure's savefig, atomically."""
    with atomic_path(path) as tmp:
        fig.savefig(tmp, **kwargs)


def remove_temporaries(directory: str | os.PathLike, stem: str | None = None) -> list[Path]:
    """Removes the temporary files this module leaves when a writer is killed; returns them.

    stem: only those of `directory/<stem>.*` (not in subdirectories): another process writing
    other files there may be alive. None: every one, in subdirectories too.
    """
    removed = []
    found = (Path(directory).rglob(".*.tmp*") if stem is None
             else Path(directory).glob(f".{stem}.*.tmp*"))
    for tmp in found:
        if tmp.is_file():
            tmp.unlink(missing_ok=True)
            removed.append(tmp)
    return removed


def finished_files(directory: str | os.PathLike, pattern: str) -> list[Path]:
    """The files under `directory` (subdirectories too) matching `pattern`, sorted, without the
    hidden temporaries of writes still under way or killed (`.<stem>.<pid>.tmp<suffix>` keeps
    the suffix, so a plain `rglob("*.json")` would count them)."""
    return sorted(p for p in Path(directory).rglob(pattern)
                  if p.is_file() and not p.name.startswith("."))


def fsync_path(path) -> None:
    """Flushes a file's or a directory's entry to disk."""
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)
