"""One exception type for everything a user can get wrong, so the CLI can print it in one line."""


class JlawError(ValueError):
    """Bad input or an unusable problem; the message says what and where."""
