"""Preloaded by multiprocessing's forkserver before it serves (``set_forkserver_preload``).

When the batch is interrupted (Ctrl-C) while it is connecting to the forkserver to start a
worker, the forkserver's accept loop reads a connection closed before the worker's file
descriptors arrived and ends with ``EOFError``. That is the batch shutting down, not an error,
so the forkserver ends without printing a traceback under the batch's one-line message. Any
other exception is printed as usual; workers forked from the forkserver restore the default
hook (``batch._init_local_worker``).
"""

from __future__ import annotations

import sys

_default_hook = sys.excepthook


def _quiet_on_closed_connection(exc_type, exc, tb) -> None:  # type: ignore[no-untyped-def]
    if issubclass(exc_type, EOFError):
        return
    _default_hook(exc_type, exc, tb)


sys.excepthook = _quiet_on_closed_connection
