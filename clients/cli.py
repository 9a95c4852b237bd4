"""The ``sofastslam`` console script.

Each subcommand lives in a module ``clients/cmd_<name>.py`` exposing
``register(subparsers)``, which adds its parser and sets ``func`` (``func(args) -> int``).
Modules are discovered here, so adding a command never edits this file.

Start-up is kept short (docs/cli.md): only the module of the command being run is imported.
The other commands appear in ``sofastslam --help`` through a stand-in parser whose name and
one-line help are read from their module's source (:func:`command_index`), without importing it,
so ``sofastslam --help`` or ``sofastslam pose`` never pay for numba, scipy, gtsam or zenoh.
"""

from __future__ import annotations

import argparse
import ast
import functools
import importlib
import logging
import pkgutil
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import clients

__all__ = ["CommandInfo", "build_parser", "command_index", "main"]

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class CommandInfo:
    """A command as its module declares it: ``sub.add_parser(name, help=...)`` inside ``register(sub)``."""

    name: str
    module: str  # e.g. "clients.cmd_pose"
    help: str | None


def _declared(module: str, path: Path) -> list[CommandInfo] | None:
    """The commands ``register`` adds, read from the module's syntax tree (None: not literal, import it)."""
    try:
        tree = ast.parse(path.read_bytes(), filename=str(path))
    except (OSError, SyntaxError, ValueError):
        return None
    register = next((n for n in tree.body if isinstance(n, ast.FunctionDef) and n.name == "register"), None)
    if register is None or not register.args.args:
        return None
    sub = register.args.args[0].arg
    found: list[CommandInfo] = []
    for node in ast.walk(register):
        if not (isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute) and node.func.attr == "add_parser"):
            continue
        if not (isinstance(node.func.value, ast.Name) and node.func.value.id == sub):
            continue  # a nested parser (e.g. `import mrclam`), not a command
        if not (node.args and isinstance(node.args[0], ast.Constant) and isinstance(node.args[0].value, str)):
            return None
        help_text: str | None = None
        for kw in node.keywords:
            if kw.arg == "help":
                if not (isinstance(kw.value, ast.Constant) and isinstance(kw.value.value, str)):
                    return None
                help_text = kw.value.value
            elif kw.arg == "aliases":
                return None
        found.append(CommandInfo(node.args[0].value, module, help_text))
    return found or None


@functools.lru_cache(maxsize=1)
def command_index() -> tuple[CommandInfo, ...]:
    """Every command of the ``clients/cmd_*.py`` modules, in module order, without importing them
    (a module whose ``register`` names its commands by anything but string literals is imported)."""
    out: list[CommandInfo] = []
    for m in sorted(pkgutil.iter_modules(clients.__path__), key=lambda m: m.name):
        if not m.name.startswith("cmd_"):
            continue
        module = f"clients.{m.name}"
        path = Path(getattr(m.module_finder, "path", "")) / f"{m.name}.py"
        declared = _declared(module, path)
        if declared is None:
            log.debug("%s: commands not declared literally; importing it", module)
            probe = argparse.ArgumentParser().add_subparsers()
            importlib.import_module(module).register(probe)
            declared = [CommandInfo(a.dest, module, a.help) for a in probe._choices_actions]
        out.extend(declared)
    return tuple(out)


def _top_parser() -> tuple[argparse.ArgumentParser, argparse._SubParsersAction]:
    parser = argparse.ArgumentParser(
        prog="sofastslam",
        description="SOFastSLAM and baselines, cross-checked against GTSAM: simulate, run, score, serve.",
    )
    parser.add_argument("-v", "--verbose", action="count", default=0, help="more logging (-vv for debug)")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    return parser, sub


def build_parser(command: str | None = None) -> argparse.ArgumentParser:
    """The full parser (every command module imported), or, with ``command``, one where only that
    command's module is imported and the others are stand-ins that list in ``--help`` (``""``: all
    stand-ins)."""
    parser, sub = _top_parser()
    loaded: set[str] = set()
    index = command_index()
    wanted = {c.module for c in index if command is None or c.name == command}
    for info in index:
        if info.module in wanted:
            if info.module not in loaded:
                importlib.import_module(info.module).register(sub)
                loaded.add(info.module)
        else:
            sub.add_parser(info.name, help=info.help, add_help=False)
    return parser


def _command_in(argv: Sequence[str]) -> str | None:
    """The command word of ``argv``: its first token that is not an option (top-level options take no value)."""
    for token in argv:
        if token == "--":
            continue
        if not token.startswith("-"):
            return token
    return None


def _silence_stdout() -> None:
    """Point stdout at /dev/null, so the interpreter's final flush raises no second BrokenPipeError
    (the recipe of the ``signal`` module's documentation, "Note on SIGPIPE")."""
    import os

    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
    except (OSError, ValueError):  # stdout already closed or not a file: nothing to flush then
        pass


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    # no command or an unknown one: only stand-ins, so argparse's own message lists the commands
    parser = build_parser(_command_in(argv) or "")
    args = parser.parse_args(argv)
    level = logging.WARNING - 10 * min(args.verbose, 2)
    logging.basicConfig(level=level, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    try:
        code = int(args.func(args) or 0)
        sys.stdout.flush()  # a reader that left shows here, not in the interpreter's exit
        return code
    except KeyboardInterrupt:
        return 130
    except BrokenPipeError:  # the reader left (`sofastslam map | head`): stop quietly, as `cat` does
        _silence_stdout()
        return 141  # 128 + SIGPIPE, what a shell reports for a writer killed by the signal
    except Exception as exc:  # noqa: BLE001 - user errors get one line; anything else is a bug: re-raised
        if not (isinstance(exc, (ValueError, OSError)) or getattr(exc, "user_error", False)):
            raise
        logging.getLogger("sofastslam").debug("command failed", exc_info=True)
        print(f"sofastslam {args.command}: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
