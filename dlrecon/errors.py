"""The one exception type for user mistakes: the CLI prints its message on one line and exits non-zero."""


class DlreconError(Exception):
    """A problem with the user's input, options or run folder (not a bug in dlrecon)."""
