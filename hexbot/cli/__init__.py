"""The `hexbot` command.

One module per group of commands, each with the same shape: `register(commands)` declares its
subcommands on the top-level parser and sets each one's `handler(args) -> exit code`; the handler
imports what it needs when it runs (numpy, the drivers, torch for a CPG gait, OpenCV for the
camera), so `hexbot --help` answers at once on the robot's small computer and an IK run imports
neither torch nor cv2. Options several commands share are declared in hexbot.cli.options.

Exit codes (hexbot.cli.options): 0 done (a stop asked for with Ctrl-C or SIGTERM included), 1 a run
that ended on a fault or a bus error (the robot was still brought to rest), or a check that found
a mismatch, 2 bad input (a one-line message, never a traceback), 130 stopped at once by a second
Ctrl-C. Nothing below the CLI imports it.
"""

from __future__ import annotations

import os
import sys
from importlib import import_module

from hexbot.cli.options import EXIT_ABORTED, EXIT_FAULT, EXIT_USAGE, Parser

COMMAND_MODULES = ("run", "drive", "experiment", "servo", "calibrate", "train", "imu", "camera", "logs", "doctor",
                   "emulate")
"""The modules of hexbot.cli that declare commands, in the order `hexbot --help` lists them."""


def build_parser() -> Parser:
    parser = Parser(prog="hexbot", description="Drive an 18-servo hexapod: run gaits, scan and calibrate the "
                    "servo bus, measure the robot, learn a CPG, emulate the robot.")
    commands = parser.add_subparsers(dest="command", required=True, parser_class=Parser)
    for name in COMMAND_MODULES:
        import_module(f"hexbot.cli.{name}").register(commands)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    from hexbot.errors import HexbotError

    try:
        code = args.handler(args)
        sys.stdout.flush()  # so that a reader gone away is told below, not at interpreter exit
        return code
    except HexbotError as e:
        print(f"hexbot: {e}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        done = "; torque disabled" if args.command in ("run", "drive") else ""
        print(f"hexbot: stopped at once{done}", file=sys.stderr)
        return EXIT_ABORTED
    except BrokenPipeError:
        # The reader of our output went away (`hexbot scan | head`): stop writing, no traceback.
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return EXIT_FAULT
