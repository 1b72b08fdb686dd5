"""The `holocart` command line: one subcommand per job, one-line errors, exit codes 0/1/2."""

from __future__ import annotations

import argparse
import importlib
import logging
import sys

import can

from bus.factory import BusError
from firmware.config import ConfigError

# subcommand -> ("module" or "module:object", help). The target has add_arguments(parser) and
# run(args) -> exit code.
COMMANDS = {
    "run": ("sim.cmd_run", "run the whole robot (controller, drivers, plant) through a scenario"),
    "check": ("sim.cmd_check", "validate a robot config and print its kinematics and bus budget"),
    "dbc": ("bus.table", "print the CAN frame table straight from bus/holocart.dbc"),
    "controller": ("sim.cmd_nodes:controller", "run only the motion controller, in real time"),
    "drivers": ("sim.cmd_nodes:drivers", "run only the motor drivers with the plant, in real time"),
    "twist": ("sim.cmd_nodes:twist", "send a twist stream (VX VY WZ) to a running controller"),
    "estop": ("sim.cmd_nodes:estop", "send the emergency stop frame"),
    "reset": ("sim.cmd_nodes:reset", "clear a latched controller FAULT"),
    "perf": ("sim.cmd_perf", "measure lockstep speed, codec and plant cost, real-time loop timing"),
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
    for name, (target, help_text) in COMMANDS.items():
        module, _, attr = target.partition(":")
        mod = importlib.import_module(module)
        if attr:
            mod = getattr(mod, attr)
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
    except (ConfigError, BusError) as exc:
        print(f"holocart: {exc}", file=sys.stderr)
        return 2
    except (can.CanError, OSError) as exc:  # an interface that cannot be opened or used
        print(f"holocart: bus error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("holocart: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:
        return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
