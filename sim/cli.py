"""The `holocart` command line: one subcommand per job, one-line errors, exit codes 0/1/2."""

from __future__ import annotations

import argparse
import importlib
import logging
import sys

from firmware.config import ConfigError

# subcommand -> (module, help). Each module has add_arguments(parser) and run(args) -> int.
COMMANDS = {
    "check": ("sim.cmd_check", "validate a robot config and print its kinematics and bus budget"),
    "dbc": ("bus.table", "print the CAN frame table straight from bus/holocart.dbc"),
}


class _Parser(argparse.ArgumentParser):
    """argparse with the project's exit code for bad usage (2) and a one-line message."""

    def error(self, message: str) -> None:  # pragma: no cover - argparse calls sys.exit itself
        self.exit(2, f"holocart: error: {message}\n")


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="holocart", description=__doc__)
    parser.add_argument("-v", "--verbose", action="store_true", help="log at INFO level")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    sub.required = True
    for name, (module, help_text) in COMMANDS.items():
        mod = importlib.import_module(module)
        p = sub.add_parser(name, help=help_text, description=(mod.__doc__ or help_text).strip())
        mod.add_arguments(p)
        p.set_defaults(_run=mod.run)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Entry point of the console script; returns the exit code."""
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING,
                        format="%(levelname)s %(name)s: %(message)s")
    try:
        return int(args._run(args) or 0)
    except ConfigError as exc:
        print(f"holocart: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("holocart: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:
        return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
