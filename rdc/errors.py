"""Errors the user can fix: the CLI prints them as one line, without a traceback."""


class UserError(Exception):
    """Bad input, bad config or a request that cannot be met; the message says what to do."""


class ConfigError(UserError):
    """A config value that is unknown, of the wrong type or out of range."""
