"""The one exception type of the project for bad input, bad models and bad files."""

from contextlib import contextmanager


class UppnetError(Exception):
    """A problem the user can fix (a bad file, a bad model folder, a bad argument).

    The message is one line that names the file (when there is one) and the problem. Command-line
    tools print it without a traceback and exit with code 2.
    """

    def __init__(self, message: str, path: object = None):
        self.path = None if path is None else str(path)
        text = message if self.path is None else f"{self.path}: {message}"
        super().__init__(text.replace("\n", " "))


class UnusableCloud(UppnetError):
    """A cloud the pipeline cannot work with (too few points after the voxel grid, all points
    coincident). ``which`` is "map" or "query", so a caller can name the right file."""

    def __init__(self, message: str, which: str, path: object = None):
        self.which = which
        super().__init__(message, path)


EXIT_BAD_INPUT = 2


def run_command(handler, *args) -> int:
    """Run a command-line handler; an UppnetError becomes ``error: <one line>`` on stderr and
    exit code 2 (no traceback). Returns the handler's exit code otherwise. While it runs, a
    warning is printed as ``warning: <one line>`` (not Python's file, line and source line)."""
    import sys
    import warnings

    def one_line(message, category, filename, lineno, line=None) -> str:
        return "warning: " + " ".join(str(message).split()) + "\n"

    shown = warnings.formatwarning
    warnings.formatwarning = one_line
    try:
        return handler(*args)
    except UppnetError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    finally:
        warnings.formatwarning = shown


@contextmanager
def naming_the_file(files: dict):
    """Turn an UnusableCloud into an UppnetError that names the file it came from
    (``files``: "map" / "query" -> path)."""
    try:
        yield
    except UnusableCloud as exc:
        detail = str(exc).split(": ", 1)[-1]
        raise UppnetError(f"unusable {exc.which}: {detail}", files[exc.which]) from None
