"""The one exception type a user can cause; the CLI prints it on one line and exits non-zero."""

REDOWNLOAD = "re-download or re-create it"


class MWMError(Exception):
    """A problem with the user's input (a file, a flag, a shape) whose message names the fix."""


def damaged(path, problem: str, fix: str = REDOWNLOAD) -> MWMError:
    """The error for a file that is damaged (truncated, bit-flipped, zeroed) or not what its
    reader expects, worded the same everywhere: "<path>: damaged file (<problem>); <fix>"."""
    problem = " ".join(problem.split())  # library messages may span lines; the CLI prints one
    return MWMError(f"{path}: damaged file ({problem}); {fix}")
