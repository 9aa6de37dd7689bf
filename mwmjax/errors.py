"""The one exception type a user can cause; the CLI prints it on one line and exits non-zero."""

REDOWNLOAD = "re-download or re-create it"


class MWMError(Exception):
    """A problem with the user's input (a file, a flag, a shape) whose message names the fix."""


def damaged(path, problem: str, fix: str = REDOWNLOAD) -> MWMError:
    """The error for a file that is damaged (truncated, bit-flipped, zeroed) or not what its
    reader expects, worded the same everywhere: "<path>: damaged file (<problem>); <fix>"."""
    problem = " ".join(problem.split())  # library messages may span lines; the CLI prints one
    return MWMError(f"{path}: damaged file ({problem}); {fix}")


def read_json_object(path, kind: str, label: str = "") -> dict:
    """The JSON object in `path` (a config file); unreadable -> MWMError "<label><path>: cannot read",
    bad JSON or not an object -> `damaged`, saying it should be `kind`."""
    import json

    try:
        d = json.loads(path.read_bytes())
    except OSError as e:
        raise MWMError(f"{label}{path}: cannot read ({e.strerror or e})") from None
    except (ValueError, RecursionError) as e:  # JSONDecodeError and UnicodeDecodeError are ValueErrors
        raise damaged(path, f"not valid JSON: {str(e):.120}") from None
    if not isinstance(d, dict):
        raise damaged(path, f"{kind} is a JSON object, this is a {type(d).__name__}")
    return d
