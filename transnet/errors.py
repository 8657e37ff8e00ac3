"""User-facing errors: one line, naming the file or key and what was expected."""


class TransnetError(Exception):
    """Bad input. The CLI prints ``error: <message>`` on one line and exits with status 2."""
