"""CLI commands for the render part (placeholder until its issue lands)."""
from __future__ import annotations

import typer


def register(app: typer.Typer) -> None:
    """Add this part's commands to the `rgbx` app."""
