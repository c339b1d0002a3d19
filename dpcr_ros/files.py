"""Atomic file writes, the package's one way to write a file that someone may read while it is written: into a
temporary file beside the target, then renamed over it, so a reader sees the old file or the new one, never half of
one, and an interrupted writer leaves no partial file under the target's name."""

from __future__ import annotations

import contextlib
import json
import os
import shutil
from pathlib import Path
from typing import Iterator


def data_name(path) -> str:
    """A data folder or file as records name it (checkpoints, manifests, reports): as the user gave it when
    relative, else its last component; never a machine's absolute path (docs name data by source, not by where
    it lies)."""
    path = Path(path)
    return path.name if path.is_absolute() else path.as_posix()


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike, suffix: str = "", sync: bool = False) -> Iterator[Path]:
    """A temporary path beside ``path`` (``.<name>.tmp<suffix>``: ``suffix`` keeps an extension a writer insists
    on, e.g. ".npz") to write to; on leaving the block it replaces ``path`` (after an fsync with ``sync``), or is
    removed when the block raised."""
    path = Path(path)
    temporary = path.with_name(f".{path.name}.tmp{suffix}")
    try:
        yield temporary
        if sync:
            with open(temporary, "rb+") as handle:
                os.fsync(handle.fileno())
        os.replace(temporary, path)
    finally:
        if temporary.exists():
            temporary.unlink()


def write_text(path: str | os.PathLike, text: str) -> None:
    with atomic_path(path) as temporary:
        temporary.write_text(text)


def write_bytes(path: str | os.PathLike, data: bytes, sync: bool = False) -> None:
    with atomic_path(path, sync=sync) as temporary:
        temporary.write_bytes(data)


def write_json(path: str | os.PathLike, value, indent: int | None = 1) -> None:
    write_text(path, json.dumps(value, indent=indent) + ("\n" if indent is not None else ""))


def replace_folder(temporary: Path, out: Path) -> None:
    """Move a complete folder into place; an existing ``out`` is replaced only once the new one is there."""
    if out.exists():
        old = out.with_name(f".{out.name}.old")
        if old.exists():
            shutil.rmtree(old)
        os.replace(out, old)
        os.replace(temporary, out)
        shutil.rmtree(old)
    else:
        os.replace(temporary, out)
