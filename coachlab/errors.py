"""Errors shared by the command line and the server."""


class UsageError(Exception):
    """Bad user input: printed as one line on stderr with exit code 2 (CLI)."""
