"""One root exception and its kinds.

Core modules raise these with a message that names the file, row or key, the
bad value and the fix. The CLI maps :class:`UsageError` to exit code 2 and
every other :class:`GtauavError` to exit code 1.
"""


class GtauavError(Exception):
    """Root of every error this package raises on purpose."""

    exit_code = 1


class UsageError(GtauavError):
    """A bad option value or combination of options."""

    exit_code = 2


class InputError(GtauavError):
    """An input file or table that cannot be used as given."""


class DatasetError(GtauavError):
    """A dataset directory that is missing parts or was built differently."""


class CRSError(InputError):
    """A coordinate reference system that is missing, unsupported or mismatched."""


def one_line(text: str, limit: int = 300) -> str:
    """A library's message as one line of at most ``limit`` characters, cut at a word (never mid-word)."""
    text = " ".join(line.strip() for line in str(text).splitlines() if line.strip())
    if len(text) <= limit:
        return text
    cut = text.rfind(" ", 0, limit)
    return text[: cut if cut > 0 else limit] + " ..."
