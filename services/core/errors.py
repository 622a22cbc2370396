"""Errors a user causes (a wrong path, a file that is not a log): the CLI prints one line, exit 2."""


class NotALog(ValueError):
    """A path that is not a readable MCAP log."""
