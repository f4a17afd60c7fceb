"""Atomic file writes for the detector and adapt layers (torch-free, so configs can use it):
a reader never sees half a file, and a crash leaves the old file or the new one."""
from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any, Callable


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
