"""Commands of this group (filled in by its step)."""

from __future__ import annotations

import typer


def register(app: typer.Typer) -> None:
    """Add this module's commands to the `refit` app."""
