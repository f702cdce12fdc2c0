"""User-facing errors.

Every mistake a user can make (an unknown name, an out-of-range hyperparameter, a bad file)
raises :class:`UserError`; the CLI turns it into one line on stderr and exit status 2.
Anything else is a bug and is allowed to show its traceback.
"""


class UserError(ValueError):
    """A problem with the user's input, reported as one readable line."""


def require(condition: bool, message: str) -> None:
    """Raise :class:`UserError` with ``message`` unless ``condition`` holds."""
    if not condition:
        raise UserError(message)
