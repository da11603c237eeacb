"""The ``jaxobs`` command: argument parsing and one-line errors only; the work lives in the package.

Each subcommand is a module ``jaxobs.commands.<name>`` with ``add_arguments(parser)`` and
``run(args) -> int``; its docstring's first line is the help text in the command list, the whole
docstring the description of ``jaxobs <name> --help``.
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
    ("fit", "fit"),
)

EXIT_CODES = """exit codes:
  0    success
  1    an unexpected error (a bug: please report the traceback); design --require-verified:
       the design is not verified
  2    bad input or an unusable result (a one-line message naming the flag, key or file)
  3    reproduce: the study finished but a stage failed (recorded in its tables)
  130  interrupted (Ctrl-C); files already in place are left as they were"""


class Parser(argparse.ArgumentParser):
    """An ``ArgumentParser`` whose usage errors are one line (exit 2), as every other error."""

    def error(self, message):
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


class HelpFormatter(argparse.RawDescriptionHelpFormatter):
    """Keeps the docstrings' layout; appends "(default: X)" where the help does not say it."""

    def _get_help_string(self, action):
        text = action.help or ""
        if ("default" in text or not action.option_strings
                or any(action.default is v for v in (None, False, argparse.SUPPRESS))):
            return text
        return text + " (default: %(default)s)"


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


def _version() -> str:
    from importlib import metadata

    try:
        return metadata.version("jaxobs")
    except metadata.PackageNotFoundError:
        return "unknown (not installed)"


def build_parser() -> argparse.ArgumentParser:
    parser = Parser(
        prog="jaxobs",
        description="JAX-accelerated nonlinear state estimation: NLPV observers, EKF, MHE.",
        epilog=EXIT_CODES + "\n\n`jaxobs COMMAND --help` describes a command and its outputs.",
        formatter_class=HelpFormatter,
    )
    parser.add_argument("--version", action="version", version=f"jaxobs {_version()}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    for name, mod in _load_commands():
        doc = (mod.__doc__ or name).strip()
        p = sub.add_parser(name, help=doc.splitlines()[0], description=doc,
                           epilog=EXIT_CODES, formatter_class=HelpFormatter)
        mod.add_arguments(p)
        p.add_argument("--quiet", action="store_true",
                       help="no progress messages (results and errors still print)")
        p.set_defaults(_run=mod.run)
    return parser


def one_line(text: str) -> str:
    """A message as one line (newlines folded)."""
    return "; ".join(part.strip() for part in str(text).splitlines() if part.strip())


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    from jaxobs._validation import JaxobsError

    try:
        return int(args._run(args) or 0)
    except JaxobsError as exc:
        print(f"jaxobs {args.command}: error: {one_line(exc)}", file=sys.stderr)
        return 2
    except (OSError, ValueError) as exc:
        print(f"jaxobs {args.command}: error: {type(exc).__name__}: {one_line(exc)}",
              file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"jaxobs {args.command}: interrupted", file=sys.stderr)
        return 130


def exit_now(code: int) -> None:
    """End the process with ``code`` once a command has returned (its files written): flush
    stdout and stderr, run the atexit handlers (``jax.distributed``'s shutdown, logging), then
    skip the interpreter's teardown with ``os._exit``: freeing every module and JAX's compiled
    programs one object at a time took 0.5-2.6 s wall (0.7 s CPU) of a ``jaxobs montecarlo``
    run on the loaded 2-core machine, 0.1-0.3 s without it (``benchmarks/montecarlo_stages.py``),
    and the operating system reclaims the memory at once."""
    import atexit
    import os

    flush_standard_streams()
    atexit._run_exitfuncs()  # CPython's own exit path runs these first, too
    flush_standard_streams()
    os._exit(code)


def flush_standard_streams() -> None:
    """Flush stdout and stderr; a closed one or a broken pipe (``jaxobs ... | head``) is
    skipped, as the interpreter's own exit would."""
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (OSError, ValueError):
            pass


def entry() -> None:
    """The ``jaxobs`` executable and ``python -m jaxobs``: ``main``, then ``exit_now``."""
    exit_now(main())


if __name__ == "__main__":
    entry()
