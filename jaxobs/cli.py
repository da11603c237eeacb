"""The ``jaxobs`` command: argument parsing and one-line errors only; the work lives in the package.

Each subcommand is a module ``jaxobs.commands.<name>`` with ``add_arguments(parser)`` and
``run(args) -> int``; its docstring's first line is the help text.
"""

from __future__ import annotations

import argparse
import importlib
import sys

# (command name, module under jaxobs.commands)
COMMANDS = (
    ("simulate", "simulate"),
    ("bounds", "bounds"),
    ("design", "design"),
    ("montecarlo", "montecarlo"),
    ("reproduce", "reproduce"),
    ("tune-mhe", "tune_mhe"),
    ("estimate", "estimate"),
)


def _load_commands():
    loaded = []
    for name, module in COMMANDS:
        try:
            mod = importlib.import_module(f"jaxobs.commands.{module}")
        except ModuleNotFoundError as exc:
            if exc.name == f"jaxobs.commands.{module}":
                continue  # not part of this build
            raise
        loaded.append((name, mod))
    return loaded


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="jaxobs",
        description="JAX-accelerated nonlinear state estimation: NLPV observers, EKF, MHE.",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    for name, mod in _load_commands():
        doc = (mod.__doc__ or name).strip().splitlines()[0]
        p = sub.add_parser(name, help=doc, description=doc)
        mod.add_arguments(p)
        p.set_defaults(_run=mod.run)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    from jaxobs._validation import JaxobsError

    try:
        return int(args._run(args) or 0)
    except JaxobsError as exc:
        print(f"jaxobs {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except (OSError, ValueError) as exc:
        print(f"jaxobs {args.command}: error: {type(exc).__name__}: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"jaxobs {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
