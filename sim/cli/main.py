"""The `holocart` command line: one subcommand per job, one-line errors, exit codes 0/1/2."""

from __future__ import annotations

import argparse
import importlib
import importlib.metadata
import logging
import os
import sys
from typing import NoReturn

import can

from holocart.firmware.errors import HolocartError

# subcommand -> ("module" or "module:object", help). The target has add_arguments(parser) and
# run(args) -> exit code.
COMMANDS = {
    "run": ("holocart.sim.cli.run", "run the whole robot (controller, drivers, plant) through a scenario"),
    "check": ("holocart.sim.cli.check", "validate a robot config and print its kinematics and bus budget"),
    "dbc": ("holocart.sim.cli.dbc", "print the CAN frame table straight from bus/holocart.dbc"),
    "controller": ("holocart.sim.cli.nodes:controller", "run only the motion controller, in real time"),
    "drivers": ("holocart.sim.cli.nodes:drivers", "run only the motor drivers with the plant, in real time"),
    "twist": ("holocart.sim.cli.nodes:twist", "send a twist stream (VX VY WZ) to a running controller"),
    "estop": ("holocart.sim.cli.nodes:estop", "send the emergency stop frame"),
    "reset": ("holocart.sim.cli.nodes:reset", "clear a latched controller FAULT"),
    "sweep": ("holocart.sim.cli.sweep", "many lockstep runs over robots, scenarios, seeds and --set axes, "
                                        "on a process pool or a Dask cluster"),
    "perf": ("holocart.sim.cli.perf", "measure lockstep speed, codec and plant cost, real-time loop timing"),
}


def _version() -> str:
    try:
        return importlib.metadata.version("holocart")
    except importlib.metadata.PackageNotFoundError:  # pragma: no cover - run from a bare checkout
        return "unknown (not installed)"


class _Parser(argparse.ArgumentParser):
    """argparse with the project's exit code for bad usage (2) and a one-line message."""

    def error(self, message: str) -> NoReturn:  # pragma: no cover - argparse calls sys.exit itself
        self.exit(2, f"holocart: error: {message}\n")


DESCRIPTION = """\
An emulator of the CAN firmware of holonomic (omni/Mecanum) robots: a motion controller, one
motor driver per wheel and a physical plant, on python-can buses (lockstep, virtual, SocketCAN).
"""

EPILOG = """\
`holocart COMMAND --help` shows a command's options. Exit codes: 0 done (every expectation
passed), 1 an expectation failed, 2 bad input (one line on stderr: file:line: field: reason)."""


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="holocart", description=DESCRIPTION, epilog=EPILOG,
                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("-v", "--verbose", action="store_true", help="log at INFO level")
    parser.add_argument("--version", action="version", version=f"holocart {_version()}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    for name, (target, help_text) in COMMANDS.items():
        module, _, attr = target.partition(":")
        mod = importlib.import_module(module)
        if attr:
            mod = getattr(mod, attr)
        # docstrings are written as plain, wrapped text: shown as they are
        p = sub.add_parser(name, help=help_text, description=(mod.__doc__ or help_text).strip(),
                           formatter_class=argparse.RawDescriptionHelpFormatter)
        mod.add_arguments(p)
        p.set_defaults(_run=mod.run)
    return parser


def _silence_stdout() -> None:
    """After EPIPE on stdout: point it at /dev/null, so what is still written (and the
    interpreter's final flush) goes nowhere, quietly."""
    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        os.close(devnull)
    except (OSError, ValueError, AttributeError):  # not a real file (e.g. captured in a test)
        pass


class _ReaderMayLeave:
    """stdout while a command runs: once its reader has gone (`holocart run ... | head -1`), the
    rest of the output goes to /dev/null and the command carries on to its own exit code."""

    def __init__(self, stream):
        self._stream = stream
        self._gone = False

    def write(self, text: str) -> int:
        try:
            return self._stream.write(text)
        except BrokenPipeError:
            self._leave()
            return len(text)

    def flush(self) -> None:
        try:
            self._stream.flush()
        except BrokenPipeError:
            self._leave()

    def _leave(self) -> None:
        if not self._gone:
            self._gone = True
            _silence_stdout()
        try:   # what was buffered for the reader goes to /dev/null now
            self._stream.flush()
        except (BrokenPipeError, ValueError):  # (a stream that is not a real file: dropped by its owner)
            pass

    def __getattr__(self, name: str):
        return getattr(self._stream, name)


def main(argv: list[str] | None = None) -> int:
    """Entry point of the console script; returns the exit code."""
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command is None:  # bare `holocart`: the usage and the list of commands
        parser.print_help(sys.stderr)
        return 2
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING,
                        format="%(levelname)s %(name)s: %(message)s")
    stdout = sys.stdout
    sys.stdout = _ReaderMayLeave(stdout)  # type: ignore[assignment]
    try:
        code = int(args._run(args) or 0)
        sys.stdout.flush()  # a closed pipe shows here at the latest, not in the interpreter's exit
        return code
    except HolocartError as exc:   # bad input of any kind: one line, exit 2
        print(f"holocart: {exc}", file=sys.stderr)
        return 2
    except (can.CanError, OSError) as exc:  # an interface that cannot be opened or used
        print(f"holocart: bus error: {_one_line(exc)}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("holocart: interrupted", file=sys.stderr)
        return 130
    finally:
        sys.stdout = stdout


def _one_line(exc: BaseException) -> str:
    text = str(exc).strip()
    return text.splitlines()[0] if text else type(exc).__name__


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
