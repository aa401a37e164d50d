"""User-facing error types.

Anything the user can fix (a path, a key in a YAML file, a malformed image) raises a
subclass of :class:`UserError`; the CLI prints its message and exits non-zero without a
traceback, while programming errors still surface with one.
"""


class UserError(Exception):
    """An error caused by the user's input, reported as a one-line message."""


class ConfigError(UserError):
    """A configuration file or override is invalid (unknown key, wrong type, bad value)."""


class DatasetError(UserError):
    """A dataset folder, file list or image is missing or malformed."""
