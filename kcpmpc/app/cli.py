"""The ``kcpmpc`` command line: train, evaluate, calibrate, record, run, calibrate-obstacles, sweep, demo.

This module holds the parser and the dispatch; each command's options and work live in
``cli_data`` (train, evaluate, calibrate, record), ``cli_run`` (run, sweep, demo; the run's model
and margin in ``cli_margins``) and ``cli_obstacles`` (calibrate-obstacles, run's --predictor),
what they share in ``cli_common``. Building the parser imports none of the scientific stack (the
names it offers: ``kcpmpc.core.names``); every input file is read and checked by its kind's light
reader (``cli_common.read_inputs``) before a command imports the layers it needs.

Bad arguments, bad scenario or model files and unwritable outputs (checked before any work)
give one line on stderr and exit status 2, never a traceback; results and figures are written
atomically (``kcpmpc.core.atomic``).
"""
from __future__ import annotations

import argparse
import contextlib
import importlib.util
import logging
import re
import sys
import warnings
from typing import Dict, List, Optional

from ..core import names
from .cli_common import COLLISION_STATUS, SUMMARY_LOGGER, UsageError, read_inputs
from .cli_data import (add_calibrate_parser, add_evaluate_parser, add_record_parser, add_train_parser, cmd_calibrate, cmd_evaluate, cmd_record, cmd_train)
from .cli_obstacles import add_calibrate_obstacles_parser, cmd_calibrate_obstacles
from .cli_run import add_demo_parser, add_run_parser, add_sweep_parser, cmd_demo, cmd_run, cmd_sweep

__all__ = ["main"]

_INVALID_CHOICE = re.compile(r"invalid choice: '(?P<value>[^']*)' \(choose from (?P<choices>.*)\)$")


class _Parser(argparse.ArgumentParser):
    """argparse with one-line errors that suggest the likely option, command or name (difflib)
    and say where the usage is."""

    def error(self, message):  # one line, not usage + error
        from ..core import did_you_mean

        found = _INVALID_CHOICE.search(message)
        if found:
            choices = [c.strip().strip("'") for c in found["choices"].split(",")]
            message += did_you_mean(found["value"], choices)
        raise UsageError(f"{message}; see '{self.prog} --help'")

    def option_names(self) -> List[str]:
        """Every option string this parser (not its subcommands) accepts."""
        return [o for action in self._actions for o in action.option_strings]

    def parse_args(self, args=None, namespace=None):
        """As argparse's, but an unknown option names the likely one of its command."""
        from ..core import did_you_mean

        namespace, extras = self.parse_known_args(args, namespace)
        if extras:
            command = self.commands.get(getattr(namespace, "command", None) or "", self)
            unknown = extras[0]
            hint = did_you_mean(unknown.split("=")[0], command.option_names()) if unknown.startswith("-") else ""
            raise UsageError(f"unrecognized argument {unknown!r}{hint}; see '{command.prog} --help'")
        return namespace

    @property
    def commands(self) -> dict:
        """The subcommands' parsers by name (empty for a parser without subcommands)."""
        for action in self._actions:
            if isinstance(action, argparse._SubParsersAction):  # third-party private: argparse's only route to its subparsers
                return dict(action.choices)
        return {}


# -- the parser: the names it offers are known without importing the registries ------------------
def registry_names() -> Dict[str, List[str]]:
    """The names of each registry of ``kcpmpc.core.names.REGISTRIES`` that the command line
    accepts: kcpmpc's own, then those of installed packages' entry points (not loaded; one scan of
    the installed packages), then any registered in this process (when the registry's module is
    imported)."""
    from ..core import entry_point_names

    declared = entry_point_names([group for _, _, group, _ in names.REGISTRIES.values() if group])
    out = {}
    for kind, (module, lister, group, built_in) in names.REGISTRIES.items():
        found = list(built_in)
        package, optional = names.OPTIONAL_NAMES.get(kind, ("", ()))
        if optional and importlib.util.find_spec(package) is not None:  # found, not imported
            found += optional
        found += [n for n in declared.get(group or "", []) if n not in found]
        if module in sys.modules:
            found += [n for n in getattr(sys.modules[module], lister)() if n not in found]
        out[kind] = found
    return out


def build_parser() -> _Parser:
    """The ``kcpmpc`` parser: each command's options from its module, then the options every
    command shares (--force, --fail-on-collision, -v/-q)."""
    offered = registry_names()
    p = _Parser(prog="kcpmpc", description="Safe navigation with Koopman models, conformal "
                "prediction and MPC.")
    sub = p.add_subparsers(dest="command", parser_class=_Parser, metavar="COMMAND")
    sub.required = True
    verbosity_args(p, argparse.SUPPRESS)
    t = add_train_parser(sub, offered["system"])
    e = add_evaluate_parser(sub, offered["system"])
    c = add_calibrate_parser(sub, offered["system"])
    r = add_run_parser(sub, offered)
    add_calibrate_obstacles_parser(sub, offered["predictor"])
    s = add_sweep_parser(sub, offered)
    d = add_demo_parser(sub)
    rec = add_record_parser(sub)
    for q in (t, e, c, r, s, d, rec):
        q.add_argument("--force", action="store_true",
                       help="write an output through a symlink that leads out of its folder")
    for q in (r, s):
        q.add_argument("--fail-on-collision", action="store_true",
                       help=f"exit with status {COLLISION_STATUS} when a run has a collision step "
                       "(after writing its outputs)")
    for q in sub.choices.values():
        verbosity_args(q, argparse.SUPPRESS)
    p.set_defaults(verbose=0, quiet=0)
    return p


# -- what the command line says: -v / -q, one line per message ---------------------------------------
def verbosity_args(q, default) -> None:
    """-v / -q (repeatable) on a parser; on the subcommands too, so they may follow the command."""
    q.add_argument("-v", "--verbose", action="count", default=default,
                   help="more messages: -v what kcpmpc is doing (training, calibrating, caches), "
                   "-vv also debugging detail")
    q.add_argument("-q", "--quiet", action="count", default=default,
                   help="fewer messages: -q no summary line, -qq errors only")


class _LineHandler(logging.Handler):
    """Each record as one line on stderr, written through ``tqdm.write`` so that it never lands
    inside a progress bar; "kcpmpc: LEVEL: message" ("kcpmpc: message" for a run's summary)."""

    def emit(self, record: logging.LogRecord) -> None:
        from tqdm import tqdm
        from ..core import one_line

        try:
            text = one_line(record.getMessage())
            level = "" if record.name == SUMMARY_LOGGER else f"{record.levelname.lower()}: "
            tqdm.write(f"kcpmpc: {level}{text}", file=sys.stderr)
        except Exception:  # logging's contract: a broken message never stops the program
            self.handleError(record)



@contextlib.contextmanager
def messages(verbose: int = 0, quiet: int = 0):
    """kcpmpc's loggers for one command: WARNING by default (library chatter hidden), INFO with
    -v, DEBUG with -vv, ERROR with -qq; the run summary (``SUMMARY_LOGGER``, INFO) shown unless
    -q. Restored afterwards (``main`` may be called from a program that logs on its own)."""
    level = verbose - quiet
    root, summary = logging.getLogger("kcpmpc"), logging.getLogger(SUMMARY_LOGGER)
    saved = (root.level, root.propagate, summary.level)
    handler = _LineHandler()
    root.setLevel(logging.DEBUG if level >= 2 else logging.INFO if level == 1
                  else logging.WARNING if level >= -1 else logging.ERROR)
    summary.setLevel(logging.INFO if level >= 0 else logging.WARNING)
    root.addHandler(handler)
    root.propagate = False
    try:
        yield
    finally:
        root.removeHandler(handler)
        root.setLevel(saved[0])
        root.propagate = saved[1]
        summary.setLevel(saved[2])


COMMANDS = {"record": cmd_record, "train": cmd_train, "evaluate": cmd_evaluate, "calibrate": cmd_calibrate,
            "run": cmd_run, "sweep": cmd_sweep, "demo": cmd_demo,
            "calibrate-obstacles": cmd_calibrate_obstacles}


def _show_warning(message, category, filename, lineno, file=None, line=None) -> None:
    logging.getLogger("kcpmpc").warning("%s", message)


def main(argv: Optional[List[str]] = None) -> int:
    """Run one command; bad input (arguments, scenario or model files, unwritable outputs) is one
    line on stderr and exit status 2; a run that failed on a worker is one line and status 1, as
    is a run with a collision step under ``--fail-on-collision`` (``COLLISION_STATUS``).
    Messages (``messages``: -v / -q) and warnings (a bypassed cache) are one line each."""
    from ..core import TaskError, dask_cluster, one_line

    try:
        with warnings.catch_warnings():
            warnings.showwarning = _show_warning
            args = build_parser().parse_args(argv)
            args.documents = read_inputs(args)   # every input file checked before the heavy imports
            with messages(args.verbose, args.quiet), dask_cluster(getattr(args, "dask", None)):
                return COMMANDS[args.command](args)
    except TaskError as exc:  # a run failed on a worker: one line, not a bad input
        print(f"kcpmpc: error: {one_line(str(exc))}", file=sys.stderr)
        return 1
    except (UsageError, ValueError, OSError) as exc:  # bad input (arguments, files, outputs)
        # one line whatever a path or a value holds (a newline in a file name included)
        print(f"kcpmpc: error: {one_line(str(exc))}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("kcpmpc: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
