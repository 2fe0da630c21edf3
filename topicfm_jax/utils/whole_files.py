"""Files that appear whole or not at all: written under a temporary name beside the target, renamed into
place (`os.replace`, atomic within a file system) once complete.

A run killed while writing leaves the target as it was (absent, or its previous complete version) and the
temporary `.NAME.partial`, which the next write of the same target replaces; so a later run never takes a
half-written file for a finished one.
"""

from __future__ import annotations

import contextlib
import os
import shutil
from pathlib import Path


def partial_path(path: str | Path) -> Path:
    """The temporary name of `path` while it is written: `.NAME.partial` in the same folder."""
    path = Path(path)
    return path.with_name(f".{path.name}.partial")


def remove(path: Path) -> None:
    """Delete a file or a folder tree (nothing when absent)."""
    if path.is_dir() and not path.is_symlink():
        shutil.rmtree(path)
    else:
        path.unlink(missing_ok=True)


@contextlib.contextmanager
def written_whole(path: str | Path, folder: bool = False):
    """Yield the temporary path to write `path` under; on a clean exit it replaces `path`, on an error it is
    deleted (and `path` left as it was). folder=True: the temporary path is a new empty folder, and an old
    folder at `path` is removed just before the rename."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = partial_path(path)
    remove(tmp)  # a killed run's leftover
    if folder:
        tmp.mkdir()
    try:
        yield tmp
        if folder and path.exists():
            remove(path)
        os.replace(tmp, path)
    except BaseException:
        remove(tmp)
        raise


__all__ = ["partial_path", "remove", "written_whole"]
