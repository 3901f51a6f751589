"""One exception family, so the CLI can print a single clear line instead of a stack trace."""


class UndeepvoError(Exception):
    """Base class for every error the user can fix (bad input, bad arguments, bad checkpoint)."""


class DataError(UndeepvoError):
    """A file or folder is missing, unreadable or malformed. The message names the file (and line)."""


class ConfigError(UndeepvoError):
    """A configuration key or value is unknown or invalid."""


class CheckpointError(UndeepvoError):
    """A checkpoint is missing, not ours, or does not match the model it is loaded into."""


class TrainingDiverged(UndeepvoError):
    """Too many consecutive non-finite losses; the last good checkpoint is kept."""


def where(path, line=None) -> str:
    """Format ``path`` or ``path:line`` for error messages."""
    return f"{path}:{line}" if line is not None else f"{path}"
