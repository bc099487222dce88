"""CLI commands; each module exposes ``register(app)`` adding its typer command(s)."""
