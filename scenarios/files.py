"""Atomic file and folder writes, the one home of write-to-temp-then-rename: a reader never
sees half a file or folder, and a crash leaves the old one or the new. Torch-free and in the
room every other imports (``detector.files`` re-exports it)."""
from __future__ import annotations

import json
import os
import shutil
import tempfile
from contextlib import contextmanager
from pathlib import Path
from typing import Any, Callable, Iterator


def atomic_write(path: str | Path, write: Callable[[Path], Any]) -> Path:
    """``write(tmp)`` then rename tmp onto ``path`` (folder made when missing); the temp file is
    removed when ``write`` fails."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        write(tmp)
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()
    return path


def write_json(path: str | Path, obj: Any, **dumps) -> Path:
    """``obj`` as JSON at ``path``, atomically; ``dumps`` go to json.dumps (indent, default, ...)."""
    text = json.dumps(obj, **dumps)
    return atomic_write(path, lambda tmp: tmp.write_text(text))


def umask_mode() -> int:
    """The mode a plain mkdir would give (mkdtemp gives 0700 whatever the umask)."""
    mask = os.umask(0)
    os.umask(mask)
    return 0o777 & ~mask


def replace_dir(new: Path, out: Path) -> None:
    """Move folder ``new`` to ``out``; an old ``out`` is moved aside first and removed after, so
    a crash in between leaves one of the two whole."""
    old = None
    if out.exists():
        old = out.parent / f".{out.name}.old-{os.getpid()}"
        os.replace(out, old)
    os.replace(new, out)
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)


@contextmanager
def atomic_folder(path: str | Path) -> Iterator[Path]:
    """Yields an empty temp folder beside ``path``; when the block ends without an error it
    becomes ``path`` (with the umask's mode; a folder there before is replaced), else it is
    removed."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{path.name}.tmp-", dir=path.parent))
    try:
        yield tmp
        os.chmod(tmp, umask_mode())
        replace_dir(tmp, path)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
