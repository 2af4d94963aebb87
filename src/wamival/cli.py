"""The ``wamival`` command: a thin layer over the configuration tree and the stages.

Each subcommand lives beside the stage it drives, in a module with a ``register(subparsers)``
function that adds its parser and sets ``func(args, config) -> int``. Heavy imports (PyTorch, OpenCV)
happen inside the commands, so ``wamival --help`` stays fast.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence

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
    "wamival.report.commands",
)


class UsageError(Exception):
    """Raised by a command for bad input; printed as one line, exit status 2."""


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="wamival",
        description="WAMI vehicle tracking and its reliability validation.",
    )
    parser.add_argument("--version", action="version", version=f"wamival {__version__}")
    parser.add_argument("--config", metavar="TOML", help="configuration file (defaults: the paper's values)")
    parser.add_argument(
        "--set", dest="overrides", metavar="SECTION.KEY=VALUE", action="append", default=[],
        help="override one configuration value (repeatable), e.g. --set track.sigma_q=4",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in COMMAND_MODULES:
        importlib.import_module(name).register(sub)
    return parser


def load_config(args: argparse.Namespace) -> Config:
    """The configuration named by ``--config`` and ``--set``."""
    config = Config.from_toml(args.config) if args.config else Config()
    return config.with_overrides(args.overrides) if args.overrides else config


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    prog = f"wamival {args.command}" if args.command else "wamival"
    try:
        # The configuration is checked even without a command, so a bad --config/--set is reported.
        config = load_config(args)
        if not getattr(args, "func", None):
            parser.print_help()
            return 2
        return int(args.func(args, config) or 0)
    except (UsageError, ValueError, FileExistsError, FileNotFoundError, NotADirectoryError,
            IsADirectoryError, PermissionError) as exc:
        message = " ".join(str(exc).splitlines())
        print(f"{prog}: error: {message}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"{prog}: interrupted; completed outputs are kept", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
