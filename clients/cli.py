"""The ``sofastslam`` console script.

Each subcommand lives in a module ``clients/cmd_<name>.py`` exposing
``register(subparsers)``, which adds its parser and sets ``func`` (``func(args) -> int``).
Modules are discovered here, so adding a command never edits this file.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import pkgutil
import sys
from collections.abc import Sequence

import clients

__all__ = ["build_parser", "main"]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="sofastslam",
        description="SOFastSLAM and baselines, cross-checked against GTSAM: simulate, run, score, serve.",
    )
    parser.add_argument("-v", "--verbose", action="count", default=0, help="more logging (-vv for debug)")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    names = sorted(m.name for m in pkgutil.iter_modules(clients.__path__) if m.name.startswith("cmd_"))
    for name in names:
        module = importlib.import_module(f"clients.{name}")
        module.register(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    level = logging.WARNING - 10 * min(args.verbose, 2)
    logging.basicConfig(level=level, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    try:
        return int(args.func(args) or 0)
    except KeyboardInterrupt:
        return 130
    except (ValueError, OSError) as exc:
        logging.getLogger("sofastslam").debug("command failed", exc_info=True)
        print(f"sofastslam {args.command}: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
