"""Hostile files for the fuzz tests and ``benchmarks/hostile.py``: hypothesis strategies per file
kind and the hand-made corpus of the cases of issue 28.

Each kind has a strategy of file contents (bytes) and a reader (path -> anything). The property
every reader must hold: it returns, or raises ``ValueError`` with a message of one line; any
other exception (a traceback on the command line) is a failure. Strategies start from a valid
file and break it: a field replaced by an arbitrary JSON value (huge integers, NaN, deep lists
included), a field removed, the bytes truncated or flipped, or the whole file random.
"""
from __future__ import annotations

import io
import json
import struct
import zipfile
import zlib
from pathlib import Path
from typing import Any, Callable, Dict, List, Tuple

import numpy as np
from hypothesis import strategies as st

from kcpmpc.world import example_path

ROOT = Path(__file__).resolve().parents[1]
WORLD = example_path("single_obstacle").parent / "irsim" / "diff_static.yaml"
SCENARIO = example_path("single_obstacle")
MAP_YAML = example_path("single_obstacle").parent / "maps" / "cave.yaml"
MAP_IMAGE = MAP_YAML.with_suffix(".pgm")

numbers = st.one_of(st.integers(min_value=-10**400, max_value=10**400), st.floats(allow_nan=True),
                    st.sampled_from([0, -1, 1, 10**30, 2**63, 1e308, 1e-320]))
scalars = st.one_of(st.none(), st.booleans(), numbers, st.text(max_size=20))
values = st.recursive(scalars, lambda inner: st.one_of(st.lists(inner, max_size=5),
                                                       st.dictionaries(st.text(max_size=8), inner, max_size=5)),
                      max_leaves=20)


def _paths(value: Any, prefix: Tuple = ()) -> list:
    """Every path (a tuple of keys and indices) into a JSON-like value."""
    out = [prefix]
    if isinstance(value, dict):
        for k, v in value.items():
            out += _paths(v, prefix + (k,))
    elif isinstance(value, list):
        for i, v in enumerate(value):
            out += _paths(v, prefix + (i,))
    return out


def _replace(doc: Any, path: Tuple, new: Any, remove: bool) -> Any:
    if not path:
        return new
    parent = doc
    for key in path[:-1]:
        parent = parent[key]
    if remove:
        del parent[path[-1]]
    else:
        parent[path[-1]] = new
    return doc


@st.composite
def edited(draw, base: Any) -> Any:
    """``base`` (a JSON-like document) with one to three fields replaced or removed."""
    doc = json.loads(json.dumps(base))
    for _ in range(draw(st.integers(1, 3))):
        paths = _paths(doc)
        path = draw(st.sampled_from(paths))
        doc = _replace(doc, path, draw(values), remove=bool(path) and draw(st.booleans()))
    return doc


@st.composite
def broken_bytes(draw, text: bytes) -> bytes:
    """``text`` truncated, with bytes flipped, or replaced by random bytes."""
    how = draw(st.sampled_from(["truncate", "flip", "random"]))
    if how == "truncate":
        return text[:draw(st.integers(0, len(text)))]
    if how == "flip":
        data = bytearray(text)
        for _ in range(draw(st.integers(1, 8))):
            data[draw(st.integers(0, len(data) - 1))] = draw(st.integers(0, 255))
        return bytes(data)
    return draw(st.binary(max_size=2000))


def _json_bytes(doc: Any) -> bytes:
    return json.dumps(doc, allow_nan=True, default=str).encode()


def scenario_files():
    base = json.loads(SCENARIO.read_text())
    return st.one_of(edited(base).map(_json_bytes), broken_bytes(SCENARIO.read_bytes()))


def world_files():
    import yaml
    base = yaml.safe_load(WORLD.read_text())
    return st.one_of(edited(base).map(lambda d: yaml.safe_dump(d).encode()),
                     broken_bytes(WORLD.read_bytes()))


_CSV = b"episode,x,y,theta,v,omega\n0,0,0,0,0.1,0\n0,0.01,0,0,0.1,0\n0,0.02,0,0,,\n"


@st.composite
def _csv_rows(draw) -> bytes:
    cells = st.one_of(st.sampled_from(["", "nan", "inf", "1e400", str(10**30), "0x10", "\ufeff0"]),
                      numbers.map(str), st.text(max_size=10))
    rows = draw(st.lists(st.lists(cells, min_size=0, max_size=8), max_size=6))
    header = draw(st.sampled_from(["episode,x,y,theta,v,omega", "\ufeffepisode,x,y,theta,v,omega",
                                   "episode,x,y", "x,y,theta,v,omega,episode"]))
    return (header + "\n" + "\n".join(",".join(r) for r in rows)).encode("utf-8", "surrogatepass")


def csv_files():
    return st.one_of(_csv_rows(), broken_bytes(_CSV))


def _npz_bytes(arrays: Dict[str, np.ndarray]) -> bytes:
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    return buf.getvalue()


def _valid_npz() -> Dict[str, np.ndarray]:
    return {"episode": np.array([0, 0, 0]), "states": np.zeros((3, 3)),
            "inputs": np.array([[0.1, 0.0], [0.1, 0.0], [np.nan, np.nan]]),
            "state_names": np.array(["x", "y", "theta"]), "input_names": np.array(["v", "omega"])}


@st.composite
def _npz_edited(draw) -> bytes:
    arrays = _valid_npz()
    key = draw(st.sampled_from(sorted(arrays) + ["extra"]))
    shape = draw(st.lists(st.integers(0, 4), max_size=3))
    dtype = draw(st.sampled_from(["f8", "i8", "u8", "f4", "U3", "bool"]))
    arrays[key] = np.zeros(shape, dtype=dtype)
    if draw(st.booleans()):
        arrays.pop(draw(st.sampled_from(sorted(arrays))))
    return _npz_bytes(arrays)


@st.composite
def _npz_declared(draw) -> bytes:
    """An npz whose member declares a shape it does not hold (the headers are read first)."""
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as zf:
        head = io.BytesIO()
        shape = tuple(draw(st.lists(st.integers(0, 10**7), min_size=1, max_size=3)))
        np.lib.format.write_array_header_1_0(head, {"descr": draw(st.sampled_from(["<f8", "|O", "<U5", ">i4"])),
                                                    "fortran_order": False, "shape": shape})
        zf.writestr(draw(st.sampled_from(["states.npy", "episode.npy", "other.npy", "states"])),
                    head.getvalue() + draw(st.binary(max_size=64)))
    return buf.getvalue()


def npz_files():
    return st.one_of(_npz_edited(), _npz_declared(), broken_bytes(_npz_bytes(_valid_npz())))


def calibration_records():
    from kcpmpc.pipeline import Calibration
    from kcpmpc.pipeline.calibration import DeployedCalibration
    from kcpmpc.safety import ConformalCalibrator
    cal = Calibration(ConformalCalibrator().fit_scores(np.linspace(0.0, 0.1, 50)))
    cal.deployed["0.9"] = DeployedCalibration(0.9, 0.05, ConformalCalibrator().fit_scores(np.full(30, 0.01)),
                                              [(0.05, 0.04)], True)
    return edited(cal.to_dict()).map(_json_bytes)


def model_files(model_bytes: bytes):
    """A valid model archive's header edited, or its bytes broken."""
    with zipfile.ZipFile(io.BytesIO(model_bytes)) as zf:
        members = {i.filename: zf.read(i) for i in zf.infolist()}
    header = json.loads(members["header.json"])

    def rebuild(doc: Any) -> bytes:
        buf = io.BytesIO()
        with zipfile.ZipFile(buf, "w", compression=zipfile.ZIP_DEFLATED) as zf:
            for name, blob in {**members, "header.json": _json_bytes(doc)}.items():
                zf.writestr(name, blob)
        return buf.getvalue()

    return st.one_of(edited(header).map(rebuild), broken_bytes(model_bytes))


# -- readers ----------------------------------------------------------------------------------------
def read_scenario(path: Path) -> Any:
    from kcpmpc.world import load_scenario
    return load_scenario(path)


def read_world(path: Path) -> Any:
    from kcpmpc.integrations import load_world
    return load_world(path)


def read_csv(path: Path) -> Any:
    from kcpmpc.models import Trajectories
    from kcpmpc.world.systems import Unicycle
    return Trajectories.load(path, Unicycle())


read_npz = read_csv


def read_calibration(path: Path) -> Any:
    from kcpmpc.core import loads
    from kcpmpc.pipeline import Calibration
    return Calibration.from_dict(loads(path.read_bytes(), max_bytes=2**20, max_depth=32, allow_constants=True))


def map_files():
    """A ROS map YAML edited field by field or byte by byte (its image the shipped cave's)."""
    import yaml
    base = yaml.safe_load(MAP_YAML.read_text())
    return st.one_of(edited(base).map(lambda d: yaml.safe_dump(d).encode()),
                     broken_bytes(MAP_YAML.read_bytes()))


def map_images():
    """The shipped cave's PGM image with its bytes broken (its header, its pixels)."""
    return broken_bytes(MAP_IMAGE.read_bytes())


def read_map(path: Path) -> Any:
    """A map YAML whose image is the shipped cave's (copied beside it once)."""
    import yaml

    from kcpmpc.world.occupancy import read_map_yaml
    image = path.parent / Path(yaml.safe_load(MAP_YAML.read_text())["image"]).name
    if not image.exists():
        image.write_bytes(MAP_IMAGE.read_bytes())
    return read_map_yaml(path)


def read_map_image(path: Path) -> Any:
    """A fuzzed image read through a valid map YAML that names it."""
    from kcpmpc.world.occupancy import read_map_yaml
    yaml_path = path.with_suffix(".yaml")
    yaml_path.write_text(f"image: {path.name}\nresolution: 0.05\norigin: [0.0, 0.0, 0.0]\n")
    return read_map_yaml(yaml_path)


def read_model(path: Path) -> Any:
    from kcpmpc.models import load_model
    return load_model(path)


# -- ROS bags (kcpmpc.models.bags): a ROS 2 bag folder, SQLite3 or MCAP ------------------------------
BAG_TOPICS = {"/odom": "nav_msgs/msg/Odometry", "/cmd_vel": "geometry_msgs/msg/Twist"}
_BAG_CACHE: Dict[Tuple, Dict[str, bytes]] = {}


def _bag_messages(variant: str) -> Tuple[list, Dict[str, str]]:
    """The messages [(topic, t_ns, fields)] and the topics' types of a small bag (two episodes of
    a unicycle driving a curve, odometry and commands at 10 Hz), broken as ``variant`` says."""
    out = []
    t0 = 10**9
    for episode in range(2):
        for k in range(8):
            t = t0 + k * 10**8
            out.append(("/odom", t, (0.1 * k, 0.01 * k * k, 0.05 * k)))
            out.append(("/cmd_vel", t - 10**7, (1.0, 0.5)))
        t0 += 3 * 10**9
    types = dict(BAG_TOPICS)
    if variant == "missing_topic":
        out, types = [m for m in out if m[0] == "/odom"], {"/odom": BAG_TOPICS["/odom"]}
    elif variant == "wrong_type":
        types["/cmd_vel"] = "std_msgs/msg/String"
    elif variant == "swapped_types":
        types = {"/odom": BAG_TOPICS["/cmd_vel"], "/cmd_vel": BAG_TOPICS["/odom"]}
    elif variant == "out_of_order":
        out = out[::-1]
    elif variant == "same_time":
        out = [(topic, 10**9, f) for topic, _, f in out]
    elif variant == "time_overflow":
        out = [(topic, 2**63 - 1 - i, f) for i, (topic, _, f) in enumerate(out)]
    elif variant == "no_overlap":
        out = [(topic, t + (10**15 if topic == "/cmd_vel" else 0), f) for topic, t, f in out]
    elif variant == "non_finite":
        out = [(topic, t, tuple(float("nan") if i == 1 else v for i, v in enumerate(f))) for topic, t, f in out]
    elif variant == "huge_values":
        out = [(topic, t, tuple(1e308 for _ in f)) for topic, t, f in out]
    elif variant == "empty":
        out = []
    elif variant == "one_message":
        out = out[:1]
    return out, types


BAG_VARIANTS = ("valid", "missing_topic", "wrong_type", "swapped_types", "out_of_order", "same_time",
                "time_overflow", "no_overlap", "non_finite", "huge_values", "empty", "one_message")


def bag_folder(storage: str, variant: str = "valid") -> Dict[str, bytes]:
    """A ROS 2 bag written by rosbags' own writer (``storage`` mcap or sqlite3), as its files'
    names and bytes (built once per storage and variant)."""
    key = (storage, variant)
    if key not in _BAG_CACHE:
        import tempfile

        from rosbags.rosbag2 import StoragePlugin, Writer
        from rosbags.typesys import Stores, get_typestore

        ts = get_typestore(Stores.ROS2_HUMBLE)
        T = ts.types
        messages, types = _bag_messages(variant)
        with tempfile.TemporaryDirectory() as tmp:
            path = Path(tmp) / "bag"
            plugin = StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3
            with Writer(path, version=9, storage_plugin=plugin) as writer:
                conns = {topic: writer.add_connection(topic, msgtype, typestore=ts) for topic, msgtype in types.items()}
                for topic, t, fields in messages:
                    msgtype = types[topic]
                    v3 = T["geometry_msgs/msg/Vector3"]
                    if msgtype == "nav_msgs/msg/Odometry":
                        x, y, yaw = (list(fields) + [0.0, 0.0, 0.0])[:3]
                        msg = T[msgtype](
                            header=T["std_msgs/msg/Header"](stamp=T["builtin_interfaces/msg/Time"](
                                sec=t // 10**9 % 2**31, nanosec=t % 10**9), frame_id="odom"),
                            child_frame_id="base_link",
                            pose=T["geometry_msgs/msg/PoseWithCovariance"](pose=T["geometry_msgs/msg/Pose"](
                                position=T["geometry_msgs/msg/Point"](x=float(x), y=float(y), z=0.0),
                                orientation=T["geometry_msgs/msg/Quaternion"](
                                    x=0.0, y=0.0, z=float(np.sin(yaw / 2)), w=float(np.cos(yaw / 2)))),
                                covariance=np.zeros(36)),
                            twist=T["geometry_msgs/msg/TwistWithCovariance"](
                                twist=T["geometry_msgs/msg/Twist"](linear=v3(x=0.0, y=0.0, z=0.0),
                                                                   angular=v3(x=0.0, y=0.0, z=0.0)),
                                covariance=np.zeros(36)))
                    elif msgtype == "geometry_msgs/msg/Twist":
                        v, w = (list(fields) + [0.0, 0.0])[:2]
                        msg = T[msgtype](linear=v3(x=float(v), y=0.0, z=0.0), angular=v3(x=0.0, y=0.0, z=float(w)))
                    else:
                        msg = T[msgtype](data="x")
                    writer.write(conns[topic], t, ts.serialize_cdr(msg, msgtype))
            _BAG_CACHE[key] = {p.name: p.read_bytes() for p in sorted(path.iterdir())}
    return dict(_BAG_CACHE[key])


@st.composite
def _huge_sizes(draw, data: bytes) -> bytes:
    """``data`` with an integer field overwritten by a huge one (a record length, a page count):
    2^63 - 1, 2^32 - 1 or 2^31 as 8 or 4 bytes, little or big endian, at a drawn offset."""
    if not data:
        return data
    blob = bytearray(data)
    for _ in range(draw(st.integers(1, 3))):
        value = draw(st.sampled_from([2**63 - 1, 2**32 - 1, 2**31, 2**40]))
        width = draw(st.sampled_from([4, 8]))
        order = draw(st.sampled_from(["little", "big"]))
        raw = (value % 2**(8 * width)).to_bytes(width, order)
        at = draw(st.integers(0, max(0, len(blob) - width)))
        blob[at:at + width] = raw[:len(blob) - at]
    return bytes(blob)


@st.composite
def _bags(draw) -> Dict[str, bytes]:
    """A bag folder: a variant written by rosbags in SQLite3 or MCAP storage (wrong types, missing
    topics, timestamps out of order or at the int64 limit, non-finite or huge values, empty), then
    possibly its storage file truncated, flipped, random or given huge integer fields, or its
    metadata.yaml edited or broken."""
    files = bag_folder(draw(st.sampled_from(["mcap", "sqlite3"])), draw(st.sampled_from(BAG_VARIANTS)))
    storage_name = next(n for n in files if n != "metadata.yaml")
    how = draw(st.sampled_from(["as_written", "storage_bytes", "huge_sizes", "metadata", "metadata_bytes"]))
    if how == "storage_bytes":
        files[storage_name] = draw(broken_bytes(files[storage_name]))
    elif how == "huge_sizes":
        files[storage_name] = draw(_huge_sizes(files[storage_name]))
    elif how in ("metadata", "metadata_bytes"):
        import yaml
        if how == "metadata":
            doc = draw(edited(yaml.safe_load(files["metadata.yaml"])))
            files["metadata.yaml"] = yaml.safe_dump(doc).encode()
        else:
            files["metadata.yaml"] = draw(broken_bytes(files["metadata.yaml"]))
    return files


def bag_files():
    return _bags()


def read_bag_folder(path: Path) -> Any:
    """A fuzzed bag folder read as a unicycle's episodes (``read_recorded`` with both topics)."""
    from kcpmpc.models import read_recorded
    from kcpmpc.world.systems import Unicycle
    return read_recorded(path, Unicycle(), state_topic="/odom", input_topic="/cmd_vel")


def write_case(kind: str, data: Any, folder: Path) -> Path:
    """A generated file (bytes) or bag folder ({name: bytes}) of ``kind`` written in ``folder``."""
    import shutil
    suffix, _ = READERS[kind]
    path = folder / f"fuzz{suffix}"
    if isinstance(data, dict):
        shutil.rmtree(path, ignore_errors=True)
        path.mkdir()
        for name, blob in data.items():
            (path / name).write_bytes(blob)
    else:
        path.write_bytes(data)
    return path


#: kind -> (suffix, reader)
READERS: Dict[str, Tuple[str, Callable[[Path], Any]]] = {
    "scenario": (".json", read_scenario), "world": (".yaml", read_world), "csv": (".csv", read_csv),
    "npz": (".npz", read_npz), "calibration": (".json", read_calibration), "model": (".kcp", read_model),
    "map": (".yaml", read_map), "mapimage": (".pgm", read_map_image),
    "bag": ("-bag", read_bag_folder)}


def strategy(kind: str, model_bytes: bytes = b""):
    return {"scenario": scenario_files, "world": world_files, "csv": csv_files, "npz": npz_files,
            "calibration": calibration_records, "map": map_files, "mapimage": map_images,
            "model": lambda: model_files(model_bytes), "bag": bag_files}[kind]()


def holds(kind: str, data: bytes, folder: Path) -> None:
    """The readers' property on one file: a value, or one ``ValueError`` line."""
    _, reader = READERS[kind]
    path = write_case(kind, data, folder)
    try:
        reader(path)
    except ValueError as exc:
        assert "\n" not in str(exc), str(exc)


# -- the hand-made corpus of issue 28 ---------------------------------------------------------------
def _deflated_zip(members: List[Tuple[str, bytes]]) -> bytes:
    """A zip archive of ``members`` (name, data) deflated at zlib's default level, as
    ``zipfile.ZipFile(..., compression=ZIP_DEFLATED).writestr`` writes it, with the stream and
    CRC of members holding the same bytes object computed once (APPNOTE 4.3: the local headers and
    data, the central directory, its end record)."""
    out, central, streams = io.BytesIO(), [], {}
    for name, data in members:
        if id(data) not in streams:
            c = zlib.compressobj(zlib.Z_DEFAULT_COMPRESSION, zlib.DEFLATED, -15)
            streams[id(data)] = (c.compress(data) + c.flush(), zlib.crc32(data))
        stream, crc = streams[id(data)]
        fields = (20, 0, zipfile.ZIP_DEFLATED, 0, 0x21, crc, len(stream), len(data), len(name.encode()))
        central.append((fields, name.encode(), out.tell()))
        out.write(struct.pack("<IHHHHHIIIHH", 0x04034B50, *fields, 0) + name.encode() + stream)
    start = out.tell()
    for fields, name, offset in central:
        out.write(struct.pack("<IH", 0x02014B50, 20) + struct.pack("<HHHHHIIIHHHHHII", *fields, 0, 0, 0, 0, 0, offset)
                  + name)
    out.write(struct.pack("<IHHHHIIH", 0x06054B50, 0, 0, len(central), len(central), out.tell() - start, start, 0))
    return out.getvalue()


def corpus(folder: Path) -> Dict[str, Tuple[list, Path]]:
    """The reproduced cases as files in ``folder``: name -> (kcpmpc arguments, the file)."""
    import yaml
    folder.mkdir(parents=True, exist_ok=True)
    out: Dict[str, Tuple[list, Path]] = {}

    def put(name: str, suffix: str, data: bytes, argv: list) -> None:
        path = folder / f"{name}{suffix}"
        path.write_bytes(data)
        out[name] = ([str(a).replace("{}", str(path)) for a in argv], path)

    scenario = json.loads(SCENARIO.read_text())
    put("scenario-huge-int", ".json", _json_bytes({**scenario, "max_steps": 10**400}), ["run", "{}"])
    put("scenario-deep", ".json", b"[" * 10**6 + b"]" * 10**6, ["run", "{}"])
    put("scenario-many", ".json", _json_bytes({**scenario, "obstacles": scenario["obstacles"] * 1001}),
        ["run", "{}"])
    world = yaml.safe_load(WORLD.read_text())
    deep = b"a: " + b"[" * 100_000 + b"]" * 100_000 + b"\n"
    put("world-deep", ".yaml", deep + WORLD.read_bytes(), ["run", "{}"])
    laughs = "a0: &a0 [x, x, x, x, x, x, x, x, x]\n" + "".join(
        f"a{i}: &a{i} [{', '.join([f'*a{i - 1}'] * 9)}]\n" for i in range(1, 10))
    put("world-laughs", ".yaml", laughs.encode() + WORLD.read_bytes(), ["run", "{}"])
    many = {**world, "obstacle": [{"number": 100_000, "shape": {"name": "circle", "radius": 0.1}}]}
    put("world-many", ".yaml", yaml.safe_dump(many).encode(), ["run", "{}"])
    nan_goal = json.loads(json.dumps(world))
    nan_goal["robot"][0]["goal"] = [float("nan"), 1.0, 0.0]
    put("world-nan-goal", ".yaml", yaml.safe_dump(nan_goal).encode(), ["run", "{}"])
    huge = json.loads(json.dumps(world))
    huge["world"]["step_time"] = 10**400
    put("world-huge-int", ".yaml", yaml.safe_dump(huge).encode(), ["run", "{}"])
    head = b"episode,x,y,theta,v,omega\n"
    put("csv-huge-cell", ".csv", head + b"0," + b"1" * 200_000 + b",0,0,0.1,0\n",
        ["train", "--data", "{}", "--out", folder / "out.kcp"])
    put("csv-episode-1e30", ".csv", head + b"%d,0,0,0,0.1,0\n%d,0,0,0,,\n" % (10**30, 10**30),
        ["train", "--data", "{}", "--out", folder / "out.kcp"])
    npz = io.BytesIO()
    with zipfile.ZipFile(npz, "w") as zf:
        h = io.BytesIO()
        np.lib.format.write_array_header_1_0(h, {"descr": "<f8", "fortran_order": False, "shape": (10**6, 10**6)})
        zf.writestr("states.npy", h.getvalue())
    put("npz-declares-1e12", ".npz", npz.getvalue(), ["train", "--data", "{}", "--out", folder / "out.kcp"])
    unused = io.BytesIO()   # np.savez_compressed's layout, deflated at level 1 (refused by its members)
    with zipfile.ZipFile(unused, "w", compression=zipfile.ZIP_DEFLATED, compresslevel=1) as zf:
        for key, value in {**_valid_npz(), "padding": np.zeros(2**27)}.items():   # 1 GiB of zeros, ~4 MB
            with zf.open(f"{key}.npy", "w", force_zip64=True) as member:
                np.lib.format.write_array(member, np.asanyarray(value), allow_pickle=False)
    put("npz-unused-member", ".npz", unused.getvalue(), ["train", "--data", "{}", "--out", folder / "out.kcp"])
    # zlib's default level (the ratio limit is under test); the four equal members deflated once
    zeros = bytes(250 * 2**20)
    bomb = _deflated_zip([("header.json", b"{}")] + [(f"arrays/a{i}.npy", zeros) for i in range(4)])
    put("model-zip-bomb", ".kcp", bomb, ["evaluate", "{}"])
    big_header = io.BytesIO()
    with zipfile.ZipFile(big_header, "w", compression=zipfile.ZIP_DEFLATED, compresslevel=1) as zf:
        zf.writestr("header.json", b" " * (60 * 2**20) + b"{}")
    put("model-60MiB-header", ".kcp", big_header.getvalue(), ["evaluate", "{}"])
    return out
