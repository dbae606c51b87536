"""Command-line pieces shared by ``uppnet-infer`` and ``uppnet-index``: a parser that reports
errors as one line, the value types of their options, and vector options whose value may begin
with a minus sign (``--gravity -0.1,0.2,-9.8``)."""

from __future__ import annotations

import argparse
import sys

import numpy as np

from uppnet_runtime.errors import EXIT_BAD_INPUT

__all__ = ["CommandParser", "add_levelling_options", "add_ray_options", "check_ray_options",
           "gravity_vector", "levelling_of", "positive_float", "positive_int", "sensor_origin",
           "unit_interval"]


class CommandParser(argparse.ArgumentParser):
    """argparse that reports errors as one ``error:`` line and exit status 2, and reads the
    value of a vector option (``add_vector_argument``) even when it begins with a minus sign."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self._vector_flags: set[str] = set()

    def add_vector_argument(self, flag: str, **kwargs) -> argparse.Action:
        """An option whose one value is a comma-separated vector (e.g. ``-3.2,18.6,0``)."""
        self._vector_flags.add(flag)
        return self.add_argument(flag, **kwargs)

    def parse_known_args(self, args=None, namespace=None):
        tokens = list(sys.argv[1:] if args is None else args)
        joined, index = [], 0
        while index < len(tokens):
            token = tokens[index]
            if token in self._vector_flags and index + 1 < len(tokens):
                joined.append(f"{token}={tokens[index + 1]}")     # "-3.2,..." is not a flag
                index += 2
                continue
            joined.append(token)
            index += 1
        return super().parse_known_args(joined, namespace)

    def error(self, message: str):
        print(f"error: {message}", file=sys.stderr)
        raise SystemExit(EXIT_BAD_INPUT)


def positive_int(text: str) -> int:
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1, got {value}")
    return value


def positive_float(text: str) -> float:
    value = float(text)
    if not np.isfinite(value) or value <= 0:
        raise argparse.ArgumentTypeError(f"must be a positive number, got {text}")
    return value


def unit_interval(text: str) -> float:
    value = float(text)
    if not 0.0 <= value <= 1.0:
        raise argparse.ArgumentTypeError(f"must be in [0, 1], got {text}")
    return value


def scale_factors(text: str) -> tuple[float, ...]:
    """Positive numbers f1,f2,... in ascending order (the scale ladder's factors)."""
    try:
        values = tuple(float(part) for part in text.split(","))
    except ValueError:
        values = ()
    if not values or not all(np.isfinite(v) and v > 0 for v in values) or \
            list(values) != sorted(set(values)):
        raise argparse.ArgumentTypeError(f"must be positive ascending factors like 1,2,4; got "
                                         f"{text!r}")
    return values


def gravity_vector(text: str) -> np.ndarray:
    """Three numbers gx,gy,gz, not all zero."""
    try:
        values = np.array([float(part) for part in text.split(",")])
    except ValueError:
        values = np.zeros(0)
    if values.shape != (3,) or not np.all(np.isfinite(values)) or not np.any(values):
        raise argparse.ArgumentTypeError(f"must be three numbers gx,gy,gz, not all zero; got {text!r}")
    return values


def sensor_origin(text: str) -> tuple[float, float, float] | None:
    """Three numbers x,y,z, or 'none' (None)."""
    if text.strip().lower() == "none":
        return None
    try:
        values = tuple(float(part) for part in text.split(","))
    except ValueError:
        values = ()
    if len(values) != 3 or not all(np.isfinite(values)):
        raise argparse.ArgumentTypeError(f"must be three numbers x,y,z or 'none'; got {text!r}")
    return values


def add_levelling_options(parser: argparse.ArgumentParser, clouds: str) -> None:
    """``--assume-upright`` and ``--max-tilt DEG`` (uppnet_runtime.local_frame); ``clouds``
    names what is levelled, for the help."""
    parser.add_argument("--assume-upright", action="store_true",
                        help=f"do not level {clouds} (z already points up)")
    parser.add_argument("--max-tilt", type=positive_float, default=None, metavar="DEG",
                        help=f"level {clouds} by the largest plane within DEG of their z, not the "
                             "largest at any tilt: for a sensor known to stay within DEG of "
                             "upright (a handheld puck, a tilted mount), indoors, where the "
                             "largest plane is often a wall or the ceiling")


def levelling_of(args: argparse.Namespace):
    """The ``level`` argument of the parsed levelling options: False, True or the
    LevellingCriteria of ``--max-tilt``."""
    from uppnet_runtime.errors import UppnetError
    from uppnet_runtime.local_frame import LevellingCriteria

    if args.max_tilt is None:
        return not args.assume_upright
    if args.assume_upright:
        raise UppnetError("--max-tilt levels the clouds and --assume-upright does not: give one")
    return LevellingCriteria(max_tilt_deg=args.max_tilt)


def add_ray_options(parser: argparse.ArgumentParser, work: str) -> None:
    """``--ray [ADDRESS]``, ``--workers N``, ``--worker-threads T`` (uppnet_runtime.ray_batch, ray_index);
    ``work`` names what the workers do, for the help."""
    group = parser.add_argument_group("Ray cluster (needs the extra uppnet[ray])")
    group.add_argument("--ray", nargs="?", const="", default=None, metavar="ADDRESS",
                       help=f"{work} on a Ray cluster: ADDRESS of its head (host:6379, 'auto' "
                            "for the one 'ray start' began on this machine); without ADDRESS a "
                            "local cluster. Put it after the positional arguments")
    group.add_argument("--workers", type=positive_int, default=None,
                       help="with --ray: workers (actors) to start (default: the cluster's CPUs "
                            "/ --worker-threads)")
    group.add_argument("--worker-threads", type=positive_int, default=1,
                       help="with --ray: threads (and CPUs) per worker (default %(default)s)")


def check_ray_options(args: argparse.Namespace) -> None:
    """--workers / --worker-threads need --ray; an ADDRESS that is a file means --ray stood
    before an input and took it."""
    from pathlib import Path

    from uppnet_runtime.errors import UppnetError

    if args.ray is None:
        if args.workers is not None or args.worker_threads != 1:
            raise UppnetError("--workers and --worker-threads need --ray")
        return
    if args.ray and Path(args.ray).is_file():
        raise UppnetError("--ray took this input as its ADDRESS; put --ray after the inputs or "
                          "write --ray=ADDRESS", args.ray)
