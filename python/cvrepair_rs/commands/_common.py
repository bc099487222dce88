"""Shared CLI plumbing: turning cvrepair errors into one clear line and a non-zero exit."""

from __future__ import annotations

import contextlib
from collections.abc import Iterator

import typer
from rich.console import Console

from cvrepair_rs.errors import CvRepairError

console = Console(stderr=True)


@contextlib.contextmanager
def user_errors() -> Iterator[None]:
    """Print a :class:`CvRepairError` as ``error: <message>`` and exit with status 2."""
    try:
        yield
    except CvRepairError as exc:
        console.print(f"[bold red]error[/]: {type(exc).__name__}: {exc}", highlight=False)
        raise typer.Exit(code=2) from None
