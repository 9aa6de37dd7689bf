"""The one exception type a user can cause; the CLI prints it on one line and exits non-zero."""


class MWMError(Exception):
    """A problem with the user's input (a file, a flag, a shape) whose message names the fix."""
