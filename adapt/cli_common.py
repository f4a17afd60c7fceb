"""Helpers every `rgbx` command group shares: one JSON object on stdout, with its environment."""
from __future__ import annotations

import json
import sys

import typer

from adapt.envinfo import with_environment


def emit(obj, as_json: bool, text: str = "") -> None:
    """``--json``: one object on stdout with the environment it was computed in; else ``text``."""
    if as_json:
        sys.stdout.write(json.dumps(with_environment(obj), default=str) + "\n")
    else:
        typer.echo(text)
