"""The ``qgmg`` console command: a thin dispatcher over the library.

Each part of the system registers its own subcommands from a small ``commands`` module
(``register(subparsers)``), whose heavy imports stay inside the handlers so ``qgmg --help`` is fast.
"""

from __future__ import annotations

import argparse
import importlib
import sys

from qgmg.errors import run_guarded

# Modules that contribute subcommands, in the order they appear in --help.
COMMAND_MODULES: tuple[str, ...] = (
    "qgmg.commands",
    "qgmg.sim.commands",
    "qgmg.planning.commands",
    "qgmg.store.commands",
)


def build_parser() -> argparse.ArgumentParser:
    """The full argument parser with every registered subcommand."""
    parser = argparse.ArgumentParser(
        prog="qgmg", description="Planning-query-guided model generation (qgmg)."
    )
    parser.add_argument(
        "--debug", action="store_true", help="show the traceback of every error, yours too"
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    for name in COMMAND_MODULES:
        importlib.import_module(name).register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Entry point of the console script; returns the process exit code.

    A user-caused error (``qgmg.errors.user_message``) is one line on stderr and exit status 2;
    any other exception is a bug and keeps its traceback. A bare ``ValueError`` counts as a bug:
    user errors are ``QgmgError`` subclasses, and catching every ValueError would also swallow
    the ones numpy or our own code raise on a genuine mistake.
    """
    parser = build_parser()
    args = parser.parse_args(argv)
    return run_guarded(lambda: args.func(args), f"qgmg {args.command}", args.debug)


if __name__ == "__main__":
    sys.exit(main())
