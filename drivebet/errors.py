"""Errors that the CLI reports as one clear line and a non-zero exit."""


class DrivebetError(Exception):
    """Base class: anything a user can fix (bad input, bad config, missing file)."""


class ConfigError(DrivebetError):
    """An unknown key, a wrong type or an impossible value in a config."""


class DataError(DrivebetError):
    """A missing, corrupt or mismatched data file; the message names file and field."""
