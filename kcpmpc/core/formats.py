"""The file kinds kcpmpc reads: each kind's limits (their one definition) and its light reader.

A light reader applies ``kcpmpc.core.files``'s discipline (size before parsing, structure while
parsing, every number checked) and the kind's own limits, and returns the parsed, checked
document that the kind's full loader then takes: ``kcpmpc.world.parse_scenario`` a scenario's
object, ``kcpmpc.integrations.load_world`` a world's mapping, ``kcpmpc.models.Trajectories.load``
a CSV table or an npz's arrays, ``kcpmpc.models.read_bag`` a bag's file list. The readers need
numpy, PyYAML and the standard library only, so the command line runs them on every input file
before it imports the scientific stack (a hostile file costs the interpreter's start, not
CasADi's and scikit-learn's import). Model files: ``kcpmpc.core.archive``.

Every failure is an ``InputFileError``: ``"<file>: <field>: <problem>"`` on one line.
"""
from __future__ import annotations

import csv
import io
from dataclasses import dataclass
from pathlib import Path, PurePath
from typing import Any, Dict, List, Optional, Tuple

import numpy as np

from .files import InputFileError, check_file, check_numbers, load_npz, load_yaml, read_bytes
from .jsonsafe import loads, value_depth

__all__ = ["MAX_SCENARIO_BYTES", "MAX_SCENARIO_NESTING", "MAX_OBSTACLES", "MAX_VERTICES", "MAX_TARGETS",
           "MAX_WORLD_BYTES", "MAX_WORLD_NESTING", "MAX_WORLD_NODES", "MAX_CSV_BYTES", "MAX_NPZ_BYTES",
           "MAX_NPZ_ARRAY_BYTES", "MAX_EPISODE_ID", "NPZ_MEMBERS", "MAX_BAG_BYTES", "MAX_BAG_MESSAGES",
           "MAX_METADATA_BYTES", "BAG_SUFFIXES", "MAX_MAP_BYTES", "MAX_MAP_YAML_BYTES", "MAX_MAP_CELLS",
           "MAX_MAP_YAML_NESTING", "MAX_MAP_YAML_NODES", "read_map_yaml_document", "open_map_image", "check_map_block", "check_scenario_limits", "read_scenario_document",
           "read_world_document", "CsvTable", "read_csv_table", "read_npz_arrays", "bag_files"]

# -- scenario files (docs/scenario-format.md, "Limits") -------------------------------------------
MAX_SCENARIO_BYTES = 16 * 2**20
MAX_SCENARIO_NESTING = 16
MAX_OBSTACLES = 1000       # obstacles of a scenario file, and of an IR-SIM world file
MAX_VERTICES = 64
MAX_TARGETS = 1000


def check_scenario_limits(data: Any) -> None:
    """A scenario object's limits (nesting, obstacle, target and vertex counts) and numbers
    (``check_numbers``: no NaN, no integer too big for a float), checked on the raw object before
    anything is built; ``InputFileError`` without a file name (the caller adds it)."""
    if not isinstance(data, dict):
        return   # the scenario parser says what a scenario must be
    if value_depth(data, MAX_SCENARIO_NESTING) > MAX_SCENARIO_NESTING:
        raise InputFileError(None, f"scenario: nested more than {MAX_SCENARIO_NESTING} levels deep")
    for key, limit in (("obstacles", MAX_OBSTACLES), ("targets", MAX_TARGETS)):
        if isinstance(data.get(key), list) and len(data[key]) > limit:
            raise InputFileError(None, f"{key}: {len(data[key])} entries, more than the limit of {limit}")
    obstacles = data.get("obstacles")
    for i, ob in enumerate(obstacles if isinstance(obstacles, list) else []):
        v = ob.get("vertices") if isinstance(ob, dict) else None
        if isinstance(v, list) and len(v) > MAX_VERTICES:
            raise InputFileError(None, f"obstacles[{i}].vertices: {len(v)} vertices, more than the limit "
                                 f"of {MAX_VERTICES}")
    check_numbers(data)


def read_scenario_document(path: str | Path) -> Any:
    """A scenario file's JSON, its size and nesting checked before it is parsed
    (``kcpmpc.core.jsonsafe.loads``; NaN and Infinity literals read as floats) and its limits
    after (``check_scenario_limits``)."""
    raw = read_bytes(path, MAX_SCENARIO_BYTES)
    try:
        data = loads(raw, max_bytes=MAX_SCENARIO_BYTES, max_depth=MAX_SCENARIO_NESTING, allow_constants=True)
        check_scenario_limits(data)
    except InputFileError as exc:
        raise InputFileError(path, exc.message, exc.field) from None
    except ValueError as exc:
        raise InputFileError(path, str(exc)) from None
    return data


# -- occupancy maps (a ROS map_server YAML and its image) --------------------------------------------
MAX_MAP_BYTES = 64 * 2**20        # a map's image file
MAX_MAP_YAML_BYTES = 2**20
MAX_MAP_CELLS = 4096 * 4096       # an image's pixels, read from its header before it is decoded
MAX_MAP_YAML_NESTING = 8
MAX_MAP_YAML_NODES = 10_000


def read_map_yaml_document(path: str | Path) -> Any:
    """A ROS ``map_server`` map YAML's document: its size, nesting and alias expansion bounded
    (``load_yaml``); ``InputFileError`` naming the file."""
    try:
        return load_yaml(read_bytes(path, MAX_MAP_YAML_BYTES), max_bytes=MAX_MAP_YAML_BYTES,
                         max_depth=MAX_MAP_YAML_NESTING, max_nodes=MAX_MAP_YAML_NODES)
    except InputFileError as exc:
        if exc.path is not None:
            raise
        raise InputFileError(path, f"not a YAML map file ({exc.message})") from None


def open_map_image(path: str | Path, name: str):
    """A map's image opened by Pillow (any format it reads), its header only: a regular file of
    at most ``MAX_MAP_BYTES`` of at most ``MAX_MAP_CELLS`` pixels; a one-line ``ValueError``
    starting with ``name`` otherwise. The caller decodes it (and closes it)."""
    from PIL import Image, UnidentifiedImageError

    try:
        check_file(path, MAX_MAP_BYTES)
    except InputFileError as exc:
        raise ValueError(f"{name}: {exc}") from None
    try:
        img = Image.open(path)   # reads the header only
    except (UnidentifiedImageError, OSError, SyntaxError, ValueError) as exc:
        raise ValueError(f"{name}: cannot read {str(path)!r} as an image ({' '.join(str(exc).split())})") from None
    w, h = img.size
    if w * h > MAX_MAP_CELLS:
        img.close()
        raise ValueError(f"{name}: {str(path)!r} is {w} x {h} pixels, more than the limit of "
                         f"{MAX_MAP_CELLS} cells")
    return img


def check_map_block(block: Any, base: Path) -> None:
    """The files a scenario's ``map`` block names (relative to ``base``, the scenario's folder):
    the map YAML (``read_map_yaml_document``) and the image's size and dimensions
    (``open_map_image``), before anything is decoded; the block's other fields are the scenario
    parser's. A ``ValueError`` of one line."""
    if not isinstance(block, dict):
        return
    if isinstance(block.get("yaml"), str) and block["yaml"]:
        path = base / block["yaml"]
        try:
            doc = read_map_yaml_document(path)
        except InputFileError as exc:   # named as the map loader names it
            raise ValueError(f"map.yaml: {exc}") from None
        base, block = path.parent, doc if isinstance(doc, dict) else {}
    image = block.get("image")
    if isinstance(image, str) and image:
        open_map_image(Path(image) if Path(image).is_absolute() else base / image, "map.image").close()


# -- IR-SIM world files -----------------------------------------------------------------------------
MAX_WORLD_BYTES = 1_000_000
MAX_WORLD_NESTING = 32     # YAML levels of a world file
MAX_WORLD_NODES = 100_000  # YAML nodes of a world file, every alias expanded


def read_world_document(path: str | Path) -> dict:
    """An IR-SIM world file's mapping (the ``irsim`` block if the file has one): its size, its
    nesting, its aliases' expansion and its numbers checked (``load_yaml``, ``check_numbers``),
    and at most ``MAX_OBSTACLES`` obstacles (the scenario files' limit) in its obstacle groups."""
    from .validation import check_number

    try:
        data = load_yaml(read_bytes(path, MAX_WORLD_BYTES), max_bytes=MAX_WORLD_BYTES,
                         max_depth=MAX_WORLD_NESTING, max_nodes=MAX_WORLD_NODES)
        check_numbers(data)
    except InputFileError as exc:
        raise (InputFileError(path, exc.message, exc.field) if exc.path is None else exc) from None
    if isinstance(data, dict) and isinstance(data.get("irsim"), dict):
        data = data["irsim"]
    if not isinstance(data, dict):
        raise InputFileError(path, "a world file is a YAML mapping with world, robot and obstacle keys")
    groups = data.get("obstacle") or []
    count = 0
    for i, group in enumerate(groups if isinstance(groups, list) else [groups]):
        number = group.get("number", 1) if isinstance(group, dict) else 1
        try:
            count += check_number(f"obstacle[{i}].number", number, integer=True, at_least=0,
                                  at_most=MAX_OBSTACLES)
        except ValueError as exc:
            raise InputFileError(path, str(exc)) from None
        if count > MAX_OBSTACLES:
            raise InputFileError(path, f"obstacle: more than the limit of {MAX_OBSTACLES} obstacles")
    return data


# -- recorded data: CSV and npz -----------------------------------------------------------------------
#: limits of a recorded-data file: its size (CSV rows become Python lists while read), the
#: arrays an npz declares (each, and in all), and an episode id's magnitude (exact in a float)
MAX_CSV_BYTES = 64 * 2**20
MAX_NPZ_BYTES = 256 * 2**20
MAX_NPZ_ARRAY_BYTES = 256 * 2**20
MAX_EPISODE_ID = 2**53
NPZ_MEMBERS = ("episode", "states", "inputs", "state_names", "input_names")


@dataclass(frozen=True)
class CsvTable:
    """A recorded-data CSV file as read: its header (stripped names), its data rows (blank lines
    dropped; each as long as the header), the line number of each row and, if the header has the
    episode column, each row's episode id."""

    header: List[str]
    rows: List[List[str]]
    lines: List[int]
    episodes: Optional[np.ndarray]


def read_csv_table(path: str | Path, episode_column: str = "episode") -> CsvTable:
    """A CSV file of at most ``MAX_CSV_BYTES``, UTF-8 (a byte-order mark is not a column), read by
    ``csv`` (a cell over its field limit or a NUL byte is refused): no column named twice, every
    row as long as the header, the ``episode_column`` (if present) integers of at most
    ``MAX_EPISODE_ID`` in magnitude. Which columns a system needs: ``kcpmpc.models.Trajectories``."""
    raw = read_bytes(path, MAX_CSV_BYTES)
    try:
        text = raw.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        raise InputFileError(path, f"cannot read the file: not UTF-8 text ({exc.reason} at byte {exc.start})") from None
    try:
        reader = csv.reader(io.StringIO(text, newline=""))
        header = [h.strip() for h in next(reader, [])]
        for name in header:
            if header.count(name) > 1:
                raise InputFileError(path, f"line 1: column {name!r} appears twice")
        column = header.index(episode_column) if episode_column in header else None
        rows: List[List[str]] = []
        lines: List[int] = []
        ids: List[int] = []
        for row in reader:
            lineno = reader.line_num
            if not any(cell.strip() for cell in row):
                continue  # a blank line
            if len(row) != len(header):
                raise InputFileError(path, f"line {lineno}: {len(row)} values, the header has {len(header)} columns")
            if column is not None:
                ids.append(_episode_id(path, lineno, row[column].strip()))
            rows.append(row)
            lines.append(lineno)
    except csv.Error as exc:  # a cell over csv.field_size_limit(), a NUL byte
        raise InputFileError(path, f"not readable as CSV ({exc})") from None
    return CsvTable(header, rows, lines, None if column is None else np.array(ids, dtype=np.int64))


def _episode_id(path, lineno: int, cell: str) -> int:
    try:
        e = int(cell)
    except ValueError:
        raise InputFileError(path, f"line {lineno}, column 'episode': must be an integer, "
                             f"got {cell[:40]!r}") from None
    if abs(e) > MAX_EPISODE_ID:
        raise InputFileError(path, f"line {lineno}, column 'episode': must be an integer of "
                             f"at most 2^53 in magnitude, got {cell[:40]!r}")
    return e


def read_npz_arrays(path: str | Path) -> Dict[str, np.ndarray]:
    """The arrays of a recorded-data npz (``load_npz``: its members among ``NPZ_MEMBERS``, their
    declared sizes within ``MAX_NPZ_ARRAY_BYTES`` before any is decompressed)."""
    return load_npz(path, NPZ_MEMBERS, max_bytes=MAX_NPZ_BYTES, max_array_bytes=MAX_NPZ_ARRAY_BYTES,
                    max_total_bytes=MAX_NPZ_ARRAY_BYTES)


# -- ROS bags -------------------------------------------------------------------------------------
MAX_BAG_BYTES = 4 * 2**30          # a bag's files together
MAX_BAG_MESSAGES = 5_000_000       # messages on the two topics
MAX_METADATA_BYTES = 2**20
#: suffixes of ROS bags: ROS 1, and the storage files of a ROS 2 bag
BAG_SUFFIXES = (".bag", ".mcap", ".db3")


def bag_files(path: str | Path) -> Tuple[Path, List[Path]]:
    """(what ``rosbags`` opens, the files it reads): a ROS 1 ``.bag`` file, or a ROS 2 bag folder
    (named, or by one of its storage files) whose ``metadata.yaml`` lists its files; sizes and
    the metadata checked before ``rosbags`` parses anything."""
    path = Path(path)
    if path.is_file() and path.suffix.lower() == ".bag":
        check_file(path, MAX_BAG_BYTES)
        return path, [path]
    folder = path if path.is_dir() else path.parent
    if not path.exists():
        raise InputFileError(path, "no such file or folder")
    if not path.is_dir() and path.suffix.lower() not in BAG_SUFFIXES:
        raise InputFileError(path, "not a ROS bag (.bag, .mcap, .db3 or a ROS 2 bag folder)")
    meta = folder / "metadata.yaml"
    if not meta.exists():
        raise InputFileError(path, f"not a ROS 2 bag: no metadata.yaml in {folder} (a ROS 2 bag is the "
                             f"folder `ros2 bag record` writes)")
    try:
        info = load_yaml(read_bytes(meta, MAX_METADATA_BYTES), max_bytes=MAX_METADATA_BYTES,
                         max_depth=32, max_nodes=100_000)
    except InputFileError as exc:
        raise InputFileError(meta, exc.message) from None
    bag = info.get("rosbag2_bagfile_information") if isinstance(info, dict) else None
    files = bag.get("relative_file_paths") if isinstance(bag, dict) else None
    if not isinstance(files, list) or not files or not all(isinstance(f, str) for f in files):
        raise InputFileError(meta, "not a ROS 2 bag's metadata", "rosbag2_bagfile_information.relative_file_paths")
    paths = [folder / PurePath(f).name for f in files]
    total = sum(check_file(p, MAX_BAG_BYTES) for p in paths)
    if total > MAX_BAG_BYTES:
        raise InputFileError(folder, f"{total} bytes in its files, more than the limit of {MAX_BAG_BYTES}")
    return folder, paths
