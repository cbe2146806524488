"""Paths read from data, joined to their root only when they stay inside it.

A clips table's ``front_paths`` / ``surround_paths``, a dataroot's ``sample_data.filename``, an SFT
sample's image paths are data: a store or a dataroot from anyone can hold ``../../../../etc/passwd``, an
absolute path, or a relative path through a symlink that leads out of the root. Every stage that opens a
file named by data joins it here, so such a path stops the stage with one line naming the file and field
it came from instead of reading outside the root (docs/contracts.md, "Security").

"Inside" is decided on the real path (``os.path.realpath``: ``..`` and every symlink followed): the root
itself may be a symlink (a dataroot on another disk), but nothing under it may lead out. Parent folders
are resolved once per folder, and each file costs one ``lstat`` (a ``realpath`` more if it is itself a
symlink): 210,000 distinct clip-image paths, about nuScenes trainval's, took 7.6 s on a 2-core machine
at load 12, the same order as the existence check the clips stage already makes of each.
"""

from __future__ import annotations

import os
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

from kept_lib.engine.stage_api import StageInputError

#: The clips-table columns that hold image paths relative to the dataroot (docs/contracts.md, clips schema).
CLIP_PATH_COLUMNS = ("front_paths", "surround_paths")

#: How much of a hostile path (or row id) an error message echoes (a string in data can be megabytes long).
_SHOWN_CHARS = 240


def _shortened(text: str) -> str:
    return text if len(text) <= _SHOWN_CHARS else f"{text[:_SHOWN_CHARS]}... ({len(text)} characters)"


def _shown(value: Any) -> str:
    return _shortened(repr(value))


class RootedPaths:
    """Joins relative paths read from data to one root, refusing any that leaves it.

    Args:
        root: the folder the paths are relative to (a dataroot, an artifact folder).
        name: what the root is, for messages ("the dataroot").
    """

    def __init__(self, root: Path | str, name: str = "the dataroot"):
        self.root = Path(root)
        self.name = name
        self._real_root = os.path.realpath(root)
        self._prefix = self._real_root.rstrip(os.sep) + os.sep
        self._real_dirs: dict[str, str] = {}

    def _inside(self, real: str) -> bool:
        return real == self._real_root or real.startswith(self._prefix)

    def _real_dir(self, folder: str) -> str:
        real = self._real_dirs.get(folder)
        if real is None:
            real = self._real_dirs[folder] = os.path.realpath(folder)
        return real

    def problem(self, relative: Any) -> tuple[str | None, Path | None]:
        """(why ``relative`` is refused, None) or (None, its real path inside the root)."""
        if isinstance(relative, os.PathLike):
            relative = os.fspath(relative)
        if not isinstance(relative, str):
            return f"is not a path string ({type(relative).__name__})", None
        if not relative or "\x00" in relative:
            return "is empty or holds a NUL byte", None
        if os.path.isabs(relative):
            return "is an absolute path (paths in data are relative to their root)", None
        joined = os.path.join(self._real_root, relative)
        head, tail = os.path.split(joined)
        if tail in ("", ".", ".."):
            real = os.path.realpath(joined)
        else:
            real = os.path.join(self._real_dir(head), tail)
            if os.path.islink(real):  # a symlinked file: where it points is what would be opened
                real = os.path.realpath(real)
        if not self._inside(real):
            return f"resolves to {_shortened(real)}, outside {self.name} {self._real_root}", None
        return None, Path(real)

    def join(self, relative: Any, what: str) -> Path:
        """The real path of ``relative`` under the root.

        Args:
            relative: a path read from data, relative to the root.
            what: where it was read, for the error ("clips/<key>/encoder.parquet, clip 'c1', field front_paths").

        Raises:
            StageInputError: the path is not a relative path string, or it leaves the root ('..', an
                absolute path, a symlink out of it).
        """
        why, real = self.problem(relative)
        if why is not None:
            raise StageInputError(f"{_shortened(what)}: path {_shown(relative)} {why}; a path read from data must stay "
                                  "inside its root")
        return real  # type: ignore[return-value]

    def check_all(self, paths: Iterable[Any], what: str) -> None:
        """Raise (as :meth:`join`) for the first of ``paths`` that leaves the root; each distinct path once."""
        seen: set[Any] = set()
        for p in paths:
            key = p if isinstance(p, str) else repr(p)
            if key not in seen:
                seen.add(key)
                self.join(p, what)


def path_inside(root: Path | str, relative: Any, what: str) -> Path:
    """``root / relative`` as a real path, refused unless it stays inside ``root`` (see :class:`RootedPaths`)."""
    return RootedPaths(root).join(relative, what)


def check_table_paths(root: Path | str, table: Any, source: str,
                      columns: Sequence[str] = CLIP_PATH_COLUMNS, id_column: str = "clip_id") -> None:
    """Check every path of a clips table's path columns before a stage opens any of them.

    Args:
        root: the dataroot the paths are relative to.
        table: a DataFrame whose ``columns`` (those it has) hold lists of relative paths.
        source: the file the table was read from ("clips/<key>/encoder.parquet"), for the error.
        columns: the path columns.
        id_column: the column naming each row in the error.

    Raises:
        StageInputError: naming the file, the row, the field and the path that leaves the root.
    """
    rooted = RootedPaths(root)
    checked: set[str] = set()
    ids = list(table[id_column]) if id_column in table.columns else list(range(len(table)))
    for column in columns:
        if column not in table.columns:
            continue
        for row_id, paths in zip(ids, table[column]):
            for p in ([] if paths is None else paths):
                if isinstance(p, str) and p in checked:
                    continue
                rooted.join(p, f"{source}, {id_column} {_shown(row_id)}, field {column}")
                if isinstance(p, str):
                    checked.add(p)
