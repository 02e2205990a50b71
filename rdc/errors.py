"""Errors the user can fix: the CLI prints them as one line, without a traceback."""

from __future__ import annotations

import errno


class UserError(Exception):
    """Bad input, bad config or a request that cannot be met; the message says what to do."""


class ConfigError(UserError):
    """A config value that is unknown, of the wrong type or out of range."""


_OS_ADVICE = {
    errno.ENOSPC: "the disk is full: free some space there, or point the config's folder to another disk",
    errno.EDQUOT: "the disk quota is exhausted: free some space, or point the config's folder to another disk",
    errno.EFBIG: "the file grew beyond what this system allows (ulimit -f, or the file system's limit)",
    errno.EACCES: "permission denied: make the folder writable, or point the config to another one",
    errno.EPERM: "operation not permitted: make the folder writable, or point the config to another one",
    errno.EROFS: "the file system is read-only: point the config's output or workspace elsewhere",
}


def os_error_line(exc: OSError) -> str:
    """One line for a failed read or write: the file, what happened, what to do."""
    where = f"{exc.filename}: " if exc.filename else ""
    reason = exc.strerror or str(exc) or type(exc).__name__
    advice = _OS_ADVICE.get(exc.errno)
    return f"{where}{reason}" + (f" ({advice})" if advice else "")
