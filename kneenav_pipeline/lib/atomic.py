"""Atomic file writes: write to a temporary name in the same folder, then rename.

A killed run leaves the previous good file or none, never half a file (DESIGN.md conventions).
"""

from __future__ import annotations

import contextlib
import os
import tempfile
from pathlib import Path
from typing import Iterator


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; on success rename it over ``path``.

    The temporary file keeps the final suffix so that writers that pick a format from the
    extension (cv2.imwrite, pyarrow, trimesh) behave as they would on ``path``. On any exception
    the temporary file is removed and ``path`` is left untouched.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp_name = tempfile.mkstemp(prefix=f".{path.stem}.", suffix=f".tmp{path.suffix}", dir=path.parent)
    os.close(fd)
    tmp = Path(tmp_name)
    try:
        yield tmp
        if not tmp.exists():
            raise FileNotFoundError(f"writer produced no file for {path}")
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            tmp.unlink()
        raise


def replace_dir(new: str | os.PathLike, dest: str | os.PathLike) -> Path:
    """Rename the finished folder ``new`` onto ``dest``: an existing ``dest`` is moved aside first
    and removed after, so ``dest`` is always the old folder or the new one, never a mix."""
    import shutil

    new, dest = Path(new), Path(dest)
    old = None
    if dest.exists():
        old = dest.parent / f".{dest.name}.old-{os.getpid()}"
        shutil.rmtree(old, ignore_errors=True)
        dest.rename(old)
    new.rename(dest)
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)
    return dest


@contextlib.contextmanager
def built_dir(dest: str | os.PathLike, tag: str = "partial") -> Iterator[Path]:
    """Yield an empty hidden folder beside ``dest`` (``.<name>.<tag>-<pid>``) to build a folder
    in; on success it replaces ``dest`` (:func:`replace_dir`), on any exception it is removed and
    ``dest`` is left as it was. The hidden name keeps newest-version lookups off a half-built one."""
    import shutil

    dest = Path(dest)
    dest.parent.mkdir(parents=True, exist_ok=True)
    work = dest.parent / f".{dest.name}.{tag}-{os.getpid()}"
    shutil.rmtree(work, ignore_errors=True)
    work.mkdir()
    try:
        yield work
        replace_dir(work, dest)
    except BaseException:
        shutil.rmtree(work, ignore_errors=True)
        raise


def write_bytes_atomic(path: str | os.PathLike, data: bytes) -> Path:
    """Write ``data`` to ``path`` atomically; returns the path."""
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
    return Path(path)


def write_text_atomic(path: str | os.PathLike, text: str) -> Path:
    """Write UTF-8 ``text`` to ``path`` atomically; returns the path."""
    return write_bytes_atomic(path, text.encode("utf-8"))


def write_parquet_atomic(df, path: str | os.PathLike) -> Path:
    """Write a pandas DataFrame to Parquet (pyarrow) atomically; returns the path."""
    with atomic_path(path) as tmp:
        df.to_parquet(tmp, engine="pyarrow", index=False)
    return Path(path)


def write_figure_png(fig, path: str | os.PathLike, dpi: int = 110) -> Path:
    """Save a matplotlib figure as PNG atomically and close it; returns the path."""
    import matplotlib.pyplot as plt

    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=dpi)
    plt.close(fig)
    return Path(path)


# One run's per-frame files go into a fresh generation folder ``<asset dir>/g<UTC time>-<pid>/``
# and the asset's table names them relative to the asset dir (``g.../color/000000.jpg``). The
# previous generation stays until a later run has committed its table: a run killed while
# writing frames or masks leaves the files the table on disk lists untouched, and a new
# recording's frames never mix with the old ones.
GENERATION_PREFIX = "g"


def new_generation(asset_dir: str | os.PathLike) -> tuple[Path, str]:
    """(folder, name) of a new, empty generation folder under ``asset_dir``."""
    import time

    asset_dir = Path(asset_dir)
    asset_dir.mkdir(parents=True, exist_ok=True)
    name = f"{GENERATION_PREFIX}{time.strftime('%Y%m%dT%H%M%S', time.gmtime())}-{os.getpid()}"
    folder = asset_dir / name
    folder.mkdir()
    return folder, name


class Generation:
    """One run's generation folder of a per-frame asset.

    ``Generation(asset_dir, previous_paths)`` removes the folders of older and killed runs except
    the ones ``previous_paths`` (the path column of the table on disk, or None) still lists, then
    makes a new, empty folder ``.dir`` named ``.name``. The run writes its files there under
    names relative to ``.dir``; :meth:`commit` then prefixes the table's path columns with the
    generation, so they stay relative to the asset dir, and removes the ``legacy`` entries of the
    layout before generations.
    """

    def __init__(self, asset_dir: str | os.PathLike, previous_paths=None):
        self.asset_dir = Path(asset_dir)
        self.keep = referenced_generations(previous_paths) if previous_paths is not None else set()
        prune_generations(self.asset_dir, self.keep)
        self.dir, self.name = new_generation(self.asset_dir)

    @classmethod
    def for_table(cls, asset_dir: str | os.PathLike, previous_table, column: str) -> "Generation":
        """A generation that keeps the one ``previous_table[column]`` lists (``previous_table`` may be None)."""
        has = previous_table is not None and column in previous_table
        return cls(asset_dir, previous_table[column] if has else None)

    def commit(self, table, *columns: str, legacy: tuple[str, ...] = ()):
        """Prefix ``columns`` of ``table`` (in place; empty paths stay empty), prune ``legacy``; returns table."""
        for col in columns:
            table[col] = [f"{self.name}/{v}" if isinstance(v, str) and v else v for v in table[col]]
        prune_generations(self.asset_dir, self.keep | {self.name}, legacy=legacy)
        return table


def referenced_generations(paths) -> set[str]:
    """The first path component of each relative path in ``paths`` (a table's path column)."""
    return {str(p).split("/", 1)[0] for p in paths if isinstance(p, str) and "/" in p}


def prune_generations(asset_dir: str | os.PathLike, keep: set[str], legacy: tuple[str, ...] = ()) -> list[str]:
    """Remove the generation folders of ``asset_dir`` not in ``keep`` (older runs, killed runs),
    and the ``legacy`` entries (folders or files of the layout before generations) not in ``keep``.
    Returns the names removed."""
    import shutil

    asset_dir = Path(asset_dir)
    removed = []
    if not asset_dir.is_dir():
        return removed
    for entry in asset_dir.iterdir():
        # a generation folder, or the hidden work folder a killed extraction left beside one
        gen = entry.is_dir() and (entry.name.startswith(GENERATION_PREFIX) and entry.name[1:2].isdigit()
                                  or entry.name.startswith(f".{GENERATION_PREFIX}"))
        if entry.name in keep or not (gen or entry.name in legacy):
            continue
        if entry.is_dir():
            shutil.rmtree(entry, ignore_errors=True)
        else:
            entry.unlink(missing_ok=True)
        removed.append(entry.name)
    return sorted(removed)


def remove_partial_versions(models_dir: str | os.PathLike) -> list[str]:
    """Remove the hidden, half-written version folders (``.<name>...``) that killed trainings left
    under ``models/<name>/``; the newest-version lookup ignores them, but each holds weights.
    Call it from the one training step that owns the folder (runs are queued one at a time)."""
    import shutil

    models_dir = Path(models_dir)
    removed = []
    if models_dir.is_dir():
        for entry in models_dir.iterdir():
            if entry.name.startswith(".") and entry.is_dir():
                shutil.rmtree(entry, ignore_errors=True)
                removed.append(entry.name)
    return sorted(removed)
