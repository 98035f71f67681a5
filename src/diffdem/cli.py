"""The ``diffdem`` command line: one subcommand per module in diffdem.commands.

Every InputError (bad config, bad value, missing file) and every OSError (a full disk, a folder
that cannot be written) becomes one line on stderr and exit code 2; a simulation that cannot be
trusted exits 3. No traceback reaches the user.
"""

from __future__ import annotations

import argparse
import importlib
import sys

from diffdem.errors import InputError, SimulationError

#: subcommand -> module in diffdem.commands providing ``HELP``, ``add_arguments`` and ``run``
COMMANDS = {
    "drop": "drop",
    "fit-restitution": "fit_restitution",
    "verify": "verify",
    "bowl": "bowl",
    "drum": "drum",
    "sensitivity": "sensitivity",
    "calibrate": "calibrate",
}


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # usage errors: one line, exit 2
        self.exit(2, f"{self.prog}: error: {message}\n")


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="diffdem", description=__import__("diffdem").__doc__.splitlines()[0])
    parser.add_argument("--version", action="version",
                        version=f"diffdem {__import__('diffdem').__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    for name, module in COMMANDS.items():
        try:
            mod = importlib.import_module(f"diffdem.commands.{module}")
        except ModuleNotFoundError as err:
            if err.name != f"diffdem.commands.{module}":
                raise
            continue
        p = sub.add_parser(name, help=mod.HELP, description=mod.HELP)
        mod.add_arguments(p)
        p.set_defaults(_run=mod.run)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "_run", None):
        parser.print_help(sys.stderr)
        return 2
    try:
        return int(args._run(args) or 0)
    except InputError as err:
        print(f"diffdem {args.command}: error: {err}", file=sys.stderr)
        return 2
    except SimulationError as err:
        print(f"diffdem {args.command}: simulation failed: {err}", file=sys.stderr)
        return 3
    except OSError as err:  # a full disk, a folder without write permission, ...
        where = f"{err.filename}: " if err.filename else ""
        print(f"diffdem {args.command}: error: {where}{err.strerror or err} (the files "
              "written before are kept whole: every output is written to a temporary name "
              "and renamed)", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"diffdem {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
