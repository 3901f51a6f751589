"""One exception family, so the CLI can print a single clear line instead of a stack trace."""


class UndeepvoError(Exception):
    """Base class for every error the user can fix (bad input, bad arguments, bad checkpoint)."""


class DataError(UndeepvoError):
    """A file or folder is missing, unreadable or malformed. The message names the file (and line)."""


class OutputPathError(DataError):
    """An output path would overwrite an input or something undeepvo did not write, or cannot be
    written (a file where a folder is expected, a read-only folder). Raised before writing anything."""


class ConfigError(UndeepvoError):
    """A configuration key or value is unknown or invalid."""


class CheckpointError(UndeepvoError):
    """A checkpoint is missing, not ours, or does not match the model it is loaded into."""


class TrainingDiverged(UndeepvoError):
    """Too many consecutive non-finite losses; the last good checkpoint is kept."""


class Interrupted(UndeepvoError):
    """A signal (SIGINT, SIGTERM) stopped the command cleanly; ``exit_code`` is 128 + the signal number."""

    def __init__(self, message: str, exit_code: int):
        super().__init__(message)
        self.exit_code = exit_code


def where(path, line=None) -> str:
    """Format ``path`` or ``path:line`` for error messages."""
    return f"{path}:{line}" if line is not None else f"{path}"
