"""`cvrepair config` (under construction)."""

import typer


def register(app: typer.Typer) -> None:
    """Add this module's command(s) to the CLI app."""
