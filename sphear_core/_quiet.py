"""Muting a process-level file descriptor (C/C++ libraries write past Python's sys.stdout/stderr)."""

from __future__ import annotations

import contextlib
import os


@contextlib.contextmanager
def muted_fd(fd: int, stream, enabled: bool = True, *, flush_on_exit: bool = True):
    """Send file descriptor ``fd`` (1 or 2) to /dev/null inside the block; ``stream`` is its Python
    stream (sys.stdout or sys.stderr).

    ``stream`` is flushed first so earlier Python output is kept; with ``flush_on_exit`` it is
    flushed again before the descriptor comes back, so Python output written inside the block is
    muted too. If the descriptors cannot be juggled (no real fd, closed stream), nothing is muted.
    """
    if not enabled:
        yield
        return
    try:
        stream.flush()
        saved = os.dup(fd)
        devnull = os.open(os.devnull, os.O_WRONLY)
    except (OSError, ValueError, AttributeError):
        yield
        return
    try:
        os.dup2(devnull, fd)
        yield
    finally:
        if flush_on_exit:
            with contextlib.suppress(OSError, ValueError, AttributeError):
                stream.flush()
        os.dup2(saved, fd)
        os.close(saved)
        os.close(devnull)
