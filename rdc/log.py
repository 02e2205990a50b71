"""Logging set-up: a readable terminal, and with --log FILE everything (native libraries too) in FILE."""

from __future__ import annotations

import contextlib
import logging
import os
import sys

_console = None  # the terminal's stream, kept when fd 1 and 2 are sent to the log file


def console_stream():
    return _console if _console is not None else sys.stderr


def setup_logging(verbosity: int = 0, log_file: str | None = None) -> None:
    """Default: a line per step and its main figures; -v: details; -vv: also native libraries' logs."""
    root = logging.getLogger("rdc")
    root.handlers.clear()
    root.setLevel(logging.DEBUG)
    root.propagate = False
    console = logging.StreamHandler(console_stream())
    console.setLevel(logging.INFO if verbosity == 0 else logging.DEBUG)
    console.setFormatter(logging.Formatter("%(message)s" if verbosity == 0 else
                                           "%(levelname)s %(name)s: %(message)s"))
    root.addHandler(console)
    if log_file:
        handler = logging.FileHandler(log_file)
        handler.setLevel(logging.DEBUG)
        handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(name)s: %(message)s"))
        root.addHandler(handler)
    try:
        import pycolmap

        pycolmap.logging.minloglevel = 0 if verbosity >= 2 or log_file else 2
    except (ImportError, AttributeError):
        pass


@contextlib.contextmanager
def native_output_to(log_file: str | None):
    """Send what C++ libraries print on fd 1 and 2 to `log_file`; the terminal keeps our own output."""
    global _console
    if not log_file:
        yield
        return
    sys.stdout.flush()
    sys.stderr.flush()
    saved_out, saved_err = os.dup(1), os.dup(2)
    _console = os.fdopen(os.dup(2), "w", buffering=1)
    for handler in logging.getLogger("rdc").handlers:
        if isinstance(handler, logging.StreamHandler) and not isinstance(handler, logging.FileHandler):
            handler.setStream(_console)
    log_fd = os.open(log_file, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
    os.dup2(log_fd, 1)
    os.dup2(log_fd, 2)
    os.close(log_fd)
    try:
        yield
    finally:
        sys.stdout.flush()
        sys.stderr.flush()
        os.dup2(saved_out, 1)
        os.dup2(saved_err, 2)
        os.close(saved_out)
        os.close(saved_err)
        for handler in logging.getLogger("rdc").handlers:
            if handler.stream is _console:
                handler.setStream(sys.stderr)
        _console.close()
        _console = None
