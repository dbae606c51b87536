"""The one exception type of the project for bad input, bad models and bad files."""


class UppnetError(Exception):
    """A problem the user can fix (a bad file, a bad model folder, a bad argument).

    The message is one line that names the file (when there is one) and the problem. Command-line
    tools print it without a traceback and exit with code 2.
    """

    def __init__(self, message: str, path: object = None):
        self.path = None if path is None else str(path)
        text = message if self.path is None else f"{self.path}: {message}"
        super().__init__(text.replace("\n", " "))


EXIT_BAD_INPUT = 2


def run_command(handler, *args) -> int:
    """Run a command-line handler; an UppnetError becomes ``error: <one line>`` on stderr and
    exit code 2 (no traceback). Returns the handler's exit code otherwise."""
    import sys

    try:
        return handler(*args)
    except UppnetError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
