"""What every ``kcpmpc`` command shares: its usage errors, its argument types, its input files read
and checked before the heavy imports, its outputs checked before any work and written atomically.

Input files (``read_inputs``): every file a command names is read by its kind's light reader
(``kcpmpc.core.formats``, ``kcpmpc.core.archive``) before the command imports kcpmpc's
scientific layers, so a hostile file costs the interpreter's start and these readers, never
CasADi's or scikit-learn's import; the checked documents are handed to the layers' loaders
(``scenario_arg``, ``model_file``, ...), which do not read the files again.
"""
from __future__ import annotations

import argparse
import json
import logging
import os
import sys
from pathlib import Path
from typing import Any, Dict, List, Optional

from ..core import names

__all__: List[str] = []

log = logging.getLogger("kcpmpc.app.cli")   # by name: `python -m kcpmpc.app.cli` runs it as __main__

COLLISION_STATUS = 1   # exit status of --fail-on-collision when a run collided
SUMMARY_LOGGER = "kcpmpc.summary"


class UsageError(Exception):
    """A problem with what the user asked for: reported in one line, exit status 2."""


def number_arg(name: str, integer: bool = False, *, greater_than: Optional[float] = None,
                at_least: Optional[float] = None, less_than: Optional[float] = None,
                at_most: Optional[float] = None):
    """An argparse type: a number within the bounds of ``kcpmpc.core.validation.check_number``
    (strict ``greater_than``/``less_than``, inclusive ``at_least``/``at_most``), its message one
    line that quotes the value as given ("must be >= 0 and < 1, got 1.5")."""
    from ..core import check_number

    def parse(text: str):
        try:
            value: object = int(text) if integer else float(text)
        except ValueError:
            value = text
        try:
            return check_number(name, value, integer=integer, greater_than=greater_than,
                                at_least=at_least, less_than=less_than, at_most=at_most)
        except ValueError as exc:
            message = str(exc).partition(": ")[2].rsplit(", got ", 1)[0]
            raise argparse.ArgumentTypeError(f"{message}, got {text}") from None
    parse.__name__ = name  # argparse names a type by it in its own messages
    return parse


confidence_arg = number_arg("confidence", at_least=0.0, less_than=1.0)

pac_delta_arg = number_arg("pac_delta", greater_than=0.0, less_than=1.0)

positive_int = number_arg("positive_int", integer=True, at_least=1)


MAX_SEED = 2**32 - 1  # numpy's and scikit-learn's seeds are 32-bit


def seed_arg(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        value = -1
    if not 0 <= value <= MAX_SEED:
        raise argparse.ArgumentTypeError(f"must be an integer in [0, {MAX_SEED}], got {text!r}")
    return value


MAX_HORIZON = 1000  # i-step-ahead scores of a calibration


def horizon_arg(text: str) -> int:
    value = positive_int(text)
    if value > MAX_HORIZON:
        raise argparse.ArgumentTypeError(f"must be at most {MAX_HORIZON}, got {text}")
    return value


def mpc_options(text: str) -> dict:
    """--mpc KEY=VALUE,...: values are JSON (a number, or a [list] that may hold commas), checked
    by ``check_mpc_options``."""
    import re

    from ..core import check_mpc_options

    out = {}
    pairs = re.findall(r"\s*([^=,\s]+)\s*=\s*(\[[^\]]*\]|[^,]*)\s*(?:,|$)", text)
    rebuilt = ",".join(f"{k}={v}" for k, v in pairs)
    if not pairs or rebuilt.replace(" ", "") != text.replace(" ", "").rstrip(","):
        raise argparse.ArgumentTypeError(f"expected KEY=VALUE[,KEY=VALUE...], got {text!r}")
    for key, value in pairs:
        try:
            out[key] = json.loads(value)
        except json.JSONDecodeError:
            raise argparse.ArgumentTypeError(f"{key}: must be a number or a list of numbers, "
                                             f"got {value!r}") from None
    try:
        return check_mpc_options("", out)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


# -- input files: read and checked before the heavy imports ----------------------------------------
#: what ``_check_inputs`` looks at: the input files of every command
INPUT_ARGS = ("model", "data", "tracks", "obstacle_model")


def read_inputs(args) -> Dict[str, Any]:
    """Every input file the command names, read and checked by its kind's light reader before the
    heavy imports; returns {path as given: its checked document} for the commands' loaders.

    First each file exists and is a regular file (``check_file``; ``--data`` may be a ROS 2 bag's
    folder); then by kind: a model file (``--model``, ``--obstacle-model``, the ``model`` of
    evaluate and calibrate) through ``read_model_archive`` (its directory, header, checksums and
    arrays), ``--data`` through ``read_csv_table`` or ``read_npz_arrays`` (a bag: ``bag_files``,
    its sizes and metadata), the scenario argument through ``read_world_document`` (``.yaml``/
    ``.yml``) or ``read_scenario_document`` (and the files of its ``map`` block: ``check_map_block``).
    A scenario that is not a file may be a shipped example's name (``scenario_arg``)."""
    from ..core import InputFileError, check_file
    from ..core.archive import read_model_archive
    from ..core.formats import (BAG_SUFFIXES, bag_files, check_map_block, read_csv_table, read_npz_arrays,
                                read_scenario_document, read_world_document)

    for name in INPUT_ARGS:
        path = getattr(args, name, None)
        if path is not None and not (name == "data" and os.path.isdir(path)):  # a ROS 2 bag is a folder
            check_file(path, sys.maxsize)
    scenario = getattr(args, "scenario", None)
    if scenario is not None and os.path.lexists(scenario):
        check_file(scenario, sys.maxsize)
    elif scenario is not None and getattr(args, "command", None) in EXAMPLE_COMMANDS \
            and not scenario.lower().endswith((".yaml", ".yml")):
        check_scenario_name(scenario, worlds=True)
    documents: Dict[str, Any] = {}
    for name in ("model", "obstacle_model"):
        path = getattr(args, name, None)
        if path is not None:
            documents[path] = read_model_archive(path)
    data = getattr(args, "data", None)
    if data is not None:
        suffix = Path(data).suffix.lower()
        if getattr(args, "state_topic", None) or getattr(args, "input_topic", None) or os.path.isdir(data) \
                or suffix in BAG_SUFFIXES:
            bag_files(data)
        elif suffix == ".csv":
            documents[data] = read_csv_table(data, parse_columns(args).get("episode", "episode"))
        elif suffix == ".npz":
            documents[data] = read_npz_arrays(data)
    if scenario is not None and os.path.lexists(scenario) and getattr(args, "tracks", None) is None:
        if scenario.lower().endswith((".yaml", ".yml")):
            documents[scenario] = read_world_document(scenario)
        else:
            documents[scenario] = read_scenario_document(scenario)
            if isinstance(documents[scenario], dict) and "map" in documents[scenario]:
                try:   # the map YAML and its image's size and dimensions
                    check_map_block(documents[scenario]["map"], Path(scenario).parent)
                except ValueError as exc:
                    raise InputFileError(scenario, str(exc)) from None
    return documents


def documents(args) -> Dict[str, Any]:
    """The checked documents of ``read_inputs`` (empty for a namespace not made by ``main``)."""
    return getattr(args, "documents", None) or {}


def parse_columns(args) -> Dict[str, str]:
    """--columns ROLE=COLUMN,... as a dict (empty without it)."""
    columns: Dict[str, str] = {}
    text = getattr(args, "columns", None)
    for pair in (text.split(",") if text else []):
        role, sep, column = pair.partition("=")
        if not sep or not role.strip() or not column.strip():
            raise UsageError(f"--columns: expected ROLE=COLUMN[,ROLE=COLUMN...], got {text!r}")
        if role.strip() in columns:
            raise UsageError(f"--columns: role {role.strip()!r} given twice")
        columns[role.strip()] = column.strip()
    return columns


def scenario_arg(args, name: Optional[str] = None):
    """The command's scenario (``name``, default ``args.scenario``): a scenario file (from its
    checked document), or a shipped example by name; neither lists the examples."""
    from ..world import example_path, load_scenario

    name = args.scenario if name is None else name
    path = Path(name)
    if not path.exists():
        check_scenario_name(name)
        path = example_path(name)
    return load_scenario(path, documents(args).get(name))


#: the commands whose scenario argument is a file or a shipped example's (or, for run, world's) name
EXAMPLE_COMMANDS = ("run", "sweep", "record")


def check_scenario_name(name: str, worlds: bool = False) -> None:
    """A scenario argument that is no file must name a shipped example (``worlds``: or a shipped
    IR-SIM world); else one line listing the examples. Reads only the shipped folders' names, so
    it runs before the heavy imports (``read_inputs``)."""
    from ..core import did_you_mean

    examples = names.shipped_names(names.EXAMPLES_DIR, ".json")
    stem = name[:-5] if name.endswith(".json") else name
    if stem in examples or (worlds and name in names.shipped_names(names.WORLDS_DIR, ".yaml")):
        return
    raise UsageError(f"{name}: no such scenario file or shipped example{did_you_mean(stem, examples)}; "
                     f"the examples are: {', '.join(examples)}")


def parse_params(pairs: List[str]) -> dict:
    """--param KEY=VALUE pairs; values are JSON (numbers, lists, true/false), else strings."""
    out = {}
    for pair in pairs:
        key, sep, text = pair.partition("=")
        if not sep or not key:
            raise UsageError(f"--param: expected KEY=VALUE, got {pair!r}")
        if key == "dt":
            raise UsageError("--param dt: the control period is set with --dt")
        try:
            out[key] = json.loads(text)
        except json.JSONDecodeError:
            out[key] = text
    return out


def model_file(scenario, args):
    """(model, extra) of --model, checked to record the scenario's system (name, state layout,
    dt); other parameters are noted."""
    from ..models import load_model
    from ..world import layout_mismatch

    model, extra = load_model(args.model, documents(args).get(args.model))
    record = extra.get("system")
    if not isinstance(record, dict):
        raise UsageError(f"--model {args.model}: the model file records no system, so it cannot be "
                         f"checked against the scenario's {scenario.system.name}; retrain it with "
                         f"`kcpmpc train`")
    if diff := layout_mismatch(record, scenario.system):
        raise UsageError(f"--model {args.model}: it is a model of {record.get('name')!r}, which does "
                         f"not match the scenario's {scenario.system.name}: {diff}")
    if record.get("params") != scenario.system.params():
        log.warning("the model was trained with %s parameters %s, the scenario has %s",
                    scenario.system.name, record.get("params"), scenario.system.params())
    return model, extra


# -- outputs: checked before any work, written atomically ------------------------------------------
def check_outputs(files=(), directories=(), figures=(), inputs=(), force=False) -> None:
    """Every output path checked before any work starts (``kcpmpc.core.atomic.check_writable``:
    never one of the command's ``inputs``, never a special file, a symlink out of its folder only
    with ``--force``); a figure's suffix must be a format matplotlib writes."""
    from matplotlib.figure import Figure

    from ..core import check_writable

    formats = Figure().canvas.get_supported_filetypes()
    for path in figures:
        if path is not None and Path(path).suffix.lower().lstrip(".") not in formats:
            raise UsageError(f"{path}: unknown figure format {Path(path).suffix!r}; "
                             f"use one of {', '.join('.' + f for f in sorted(formats))}")
    for path in (*files, *figures):
        if path is not None:
            check_writable(path, inputs=inputs, force=force)
    for path in directories:
        check_writable(path, directory=True)


def write_json(path, obj) -> None:
    from ..core import atomic_write, dumps

    text = dumps(obj, indent=1)   # floats to the precision measured (kcpmpc.core.jsonsafe)
    with atomic_write(path) as f:
        f.write(text)


def save_figure(fig, path) -> None:
    from ..core import atomic_path

    with atomic_path(path) as tmp:  # the temporary name keeps the suffix: same format
        fig.savefig(tmp, dpi=120)
