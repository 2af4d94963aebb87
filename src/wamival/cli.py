"""The ``wamival`` command: a thin layer over the configuration tree and the stages.

Each subcommand lives beside the stage it drives, in a module with a ``register(subparsers)``
function that adds its parser and sets ``func(args, config) -> int``. Heavy imports (PyTorch, OpenCV)
happen inside the commands, so ``wamival --help`` stays fast.
"""

from __future__ import annotations

import argparse
import importlib
import os
import re
import sys
from collections.abc import Sequence
from typing import NoReturn

from wamival import __version__
from wamival.config import Config

__all__ = ["COMMAND_MODULES", "build_parser", "load_config", "main", "UsageError"]

#: Modules that register subcommands, in the order their commands appear in ``--help``.
COMMAND_MODULES: tuple[str, ...] = (
    "wamival.demo",
    "wamival.scene.commands",
    "wamival.scene.wpafb_commands",
    "wamival.detect.commands",
    "wamival.track.commands",
    "wamival.dnntest.commands",
    "wamival.campaign.commands",
    "wamival.search.commands",
    "wamival.report.commands",
    "wamival.imagespace.commands",
)


class UsageError(Exception):
    """Raised by a command for bad input; printed as one line, exit status 2."""


class _Parser(argparse.ArgumentParser):
    """An argument parser whose errors (a bad or missing option) are one line: a :class:`UsageError`
    naming the option, e.g. ``--radius must be a finite number > 0, got 'nan'``."""

    def error(self, message: str) -> NoReturn:
        message = re.sub(r"^argument ([^:]+): ", r"\1 ", message)
        raise UsageError(f"{self.prog}: error: {message} (see {self.prog} --help)")


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(
        prog="wamival",
        description="WAMI vehicle tracking and its reliability validation.",
    )
    parser.add_argument("--version", action="version", version=f"wamival {__version__}")
    parser.add_argument("--config", metavar="TOML", help="configuration file (defaults: the paper's values)")
    parser.add_argument(
        "--set", dest="overrides", metavar="SECTION.KEY=VALUE", action="append", default=[],
        help="override one configuration value (repeatable), e.g. --set track.sigma_q=4",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    for name in COMMAND_MODULES:
        importlib.import_module(name).register(sub)
    return parser


def load_config(args: argparse.Namespace) -> Config:
    """The configuration named by ``--config`` and ``--set``."""
    config = Config.from_toml(args.config) if args.config else Config()
    return config.with_overrides(args.overrides) if args.overrides else config


#: OpenMP threads that sleep at a barrier instead of spinning (set before PyTorch loads its OpenMP
#: runtime; a value the user exported wins). On a machine whose cores are shared, spinning threads
#: wait for each other's time slices at every layer: the CNNs ran 3.6x faster with PASSIVE under load
#: (BENCHMARKS.md, "Detector: throughput").
OMP_WAIT_POLICY = "PASSIVE"


def main(argv: Sequence[str] | None = None) -> int:
    os.environ.setdefault("OMP_WAIT_POLICY", OMP_WAIT_POLICY)
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except UsageError as exc:
        print(exc, file=sys.stderr)
        return 2
    prog = f"wamival {args.command}" if args.command else "wamival"
    try:
        # The configuration is checked even without a command, so a bad --config/--set is reported.
        config = load_config(args)
        if not getattr(args, "func", None):
            parser.print_help()
            return 2
        return int(args.func(args, config) or 0)
    except (UsageError, ValueError) as exc:
        message = " ".join(str(exc).splitlines())
        print(f"{prog}: error: {message}", file=sys.stderr)
        return 2
    except OSError as exc:  # disk full, read-only, no permission, a missing or existing path
        print(f"{prog}: error: {os_error_line(exc)}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"{prog}: interrupted; completed outputs are kept", file=sys.stderr)
        return 130
    except Exception as exc:  # a bug: one line for the user, the traceback in a file for the report
        where = write_traceback(exc)
        print(f"{prog}: internal error: {type(exc).__name__}: {' '.join(str(exc).splitlines())} "
              f"(traceback in {where}; please report it)", file=sys.stderr)
        return 3


def os_error_line(exc: OSError) -> str:
    """One line for an ``OSError``: the package's own message, or the system's reason and the path."""
    if exc.filename is None:
        return " ".join(str(exc).splitlines()) or type(exc).__name__
    reason = exc.strerror or type(exc).__name__
    paths = f"{exc.filename}" + (f" -> {exc.filename2}" if exc.filename2 is not None else "")
    return f"{paths}: {reason}"


def write_traceback(exc: BaseException) -> str:
    """Write the traceback of ``exc`` to a new file in the temporary directory; return its path."""
    import tempfile
    import time
    import traceback

    text = "".join(traceback.format_exception(exc))
    try:
        fd, path = tempfile.mkstemp(prefix=f"wamival-traceback-{time.strftime('%Y%m%dT%H%M%S')}-",
                                    suffix=".txt")
        with os.fdopen(fd, "w", encoding="utf-8") as fh:
            fh.write(f"wamival {__version__}\n{' '.join(sys.argv)}\n\n{text}")
    except OSError:
        return "(could not be written; the temporary directory is not writable)"
    return path


if __name__ == "__main__":
    sys.exit(main())
