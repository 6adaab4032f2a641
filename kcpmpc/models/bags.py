"""ROS bags as recorded data: odometry and velocity commands resampled to the control period.

A robot's logs are ROS 1 bags (``.bag``) or ROS 2 bags (a folder with ``metadata.yaml`` and its
SQLite3 ``.db3`` or MCAP ``.mcap`` storage files; one of those files names its folder), read with
the pure-Python ``rosbags`` library (``kcpmpc[bags]``; no ROS install). ``read_bag`` takes

* from ``state_topic`` (``nav_msgs/msg/Odometry``) the *fields* ``x``, ``y``, ``z`` (the pose's
  position), ``yaw`` (atan2(2 (w z + x y), 1 - 2 (y^2 + z^2)) of the orientation quaternion) and
  the twist ``vx``, ``vy``, ``vz``, ``wx``, ``wy``, ``wz``;
* from ``input_topic`` (``geometry_msgs/msg/Twist`` or ``TwistStamped``) the fields ``cmd_vx``,
  ``cmd_vy``, ``cmd_vz``, ``cmd_wx``, ``cmd_wy``, ``cmd_wz``.

A system's state and input takes the field of its name (``STATE_FIELDS``, ``INPUT_FIELDS``:
``theta`` is ``yaw``, ``v`` is ``vx`` or ``cmd_vx``, ``omega`` is ``wz`` or ``cmd_wz``, ...) or
the one ``columns`` (``--columns``) gives it. Every message is stamped with the time it was
recorded (the bag's log time, one clock for both topics).

**Alignment** (``align``): the odometry is split where two consecutive messages are more than
``BAG_GAP_STEPS`` control periods apart; each piece is sampled on the grid t_k = t_0 + k dt
(integer nanoseconds; t_0 the first odometry time at which a command has been received) by
linear interpolation of the states between the two odometry messages around t_k (an angle
unwrapped first and wrapped back to (-pi, pi]); the input u_k is the last command received at
or before t_k (zero-order hold, as a robot's driver holds it). A command older than
``BAG_GAP_STEPS`` periods at t_k is no command: the episode ends at that grid point and the next
one starts at the next grid point with a command. An episode needs one transition.

Reading follows ``kcpmpc.core.files``: sizes before parsing (the bag's files, ``metadata.yaml``
parsed by ``load_yaml`` before ``rosbags`` reads it, the message counts from the bag's index
before any message is read), every number checked finite, and every failure is a
``DataFileError`` naming the file and the topic or field: a missing topic, a message type that
is not the one expected, no overlap in time between the two topics, a bag ``rosbags`` cannot
read.
"""
from __future__ import annotations

import functools
from pathlib import Path
from typing import Any, Dict, List, Optional, Tuple

import numpy as np

from ..core import InputFileError, one_line
from ..core.formats import BAG_SUFFIXES, MAX_BAG_BYTES, MAX_BAG_MESSAGES, bag_files
from ..world import System
from .data import DataFileError, Trajectories, check_columns

__all__ = ["read_recorded", "read_bag", "is_bag", "BAG_SUFFIXES", "align", "quaternion_yaw", "STATE_FIELDS", "INPUT_FIELDS", "BAG_GAP_STEPS",
           "ODOMETRY", "TWIST_TYPES", "MAX_BAG_BYTES", "MAX_BAG_MESSAGES"]

BAG_GAP_STEPS = 5                  # a topic silent for more control periods splits the episode

ODOMETRY = "nav_msgs/msg/Odometry"
TWIST_TYPES = ("geometry_msgs/msg/Twist", "geometry_msgs/msg/TwistStamped")
ODOMETRY_FIELDS = ("x", "y", "z", "yaw", "vx", "vy", "vz", "wx", "wy", "wz")
COMMAND_FIELDS = ("cmd_vx", "cmd_vy", "cmd_vz", "cmd_wx", "cmd_wy", "cmd_wz")
#: a state name -> the odometry field it takes by default; an input name -> the command field
STATE_FIELDS = {"x": "x", "y": "y", "z": "z", "theta": "yaw", "yaw": "yaw", "psi": "yaw",
                "heading": "yaw", "phi": "yaw", "v": "vx", "vx": "vx", "vy": "vy", "omega": "wz",
                "w": "wz", "wz": "wz", "yaw_rate": "wz"}
INPUT_FIELDS = {"v": "cmd_vx", "vx": "cmd_vx", "vy": "cmd_vy", "omega": "cmd_wz", "w": "cmd_wz",
                "wz": "cmd_wz", "yaw_rate": "cmd_wz"}




def is_bag(path: Path) -> bool:
    """Whether ``path`` names a ROS bag: a ``BAG_SUFFIXES`` file, or a folder (a ROS 2 bag)."""
    return path.suffix.lower() in BAG_SUFFIXES or path.is_dir()


def read_recorded(path: str | Path, system: System, columns: Optional[Dict[str, str]] = None,
                  state_topic: Optional[str] = None, input_topic: Optional[str] = None,
                  document=None) -> Trajectories:
    """Recorded episodes of ``system`` from any file kcpmpc reads: a ROS bag (``read_bag``; a
    bag path or either topic given) or a CSV/npz file (``Trajectories.load``, given its
    ``document`` if already read), ``columns`` mapping roles to the file's columns or the bag's
    fields."""
    path = Path(path)
    if state_topic is not None or input_topic is not None or is_bag(path):
        return read_bag(path, system, state_topic, input_topic, columns)
    return Trajectories.load(path, system, columns, document)


def quaternion_yaw(x: np.ndarray, y: np.ndarray, z: np.ndarray, w: np.ndarray) -> np.ndarray:
    """The yaw (rotation about z, ZYX Euler angles) of unit quaternions (x, y, z, w)."""
    return np.arctan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


def _fields(role_map: Dict[str, str], names, defaults: Dict[str, str], allowed, what: str,
            system: System) -> List[str]:
    out = []
    for name in names:
        field = role_map.get(name, defaults.get(name))
        if field is None:
            raise ValueError(f"{system.name} {what} {name!r}: no field of the bag by default; give it "
                             f"with --columns {name}=FIELD (fields: {', '.join(allowed)})")
        if field not in allowed:
            raise ValueError(f"--columns {name}={field}: not a field of the {what} topic; its fields are "
                             f"{', '.join(allowed)}")
        out.append(field)
    return out


def read_bag(path: str | Path, system: System, state_topic: Optional[str], input_topic: Optional[str],
             columns: Optional[Dict[str, str]] = None) -> Trajectories:
    """The episodes of ``system`` in a ROS bag (module docstring): its states from the odometry
    of ``state_topic``, its inputs from the commands of ``input_topic``, aligned by ``align``.
    ``columns`` maps a state or input name to a field (``STATE_FIELDS``, ``INPUT_FIELDS`` by
    default). Raises ``DataFileError`` (one line naming the file and the topic or field)."""
    path = Path(path)
    if not state_topic or not input_topic:
        raise ValueError(f"{path}: a ROS bag needs --state-topic (nav_msgs/Odometry) and --input-topic "
                         f"(geometry_msgs/Twist)")
    columns = check_columns(columns or {}, system, ".bag")
    state_fields = _fields(columns, system.state_names, STATE_FIELDS, ODOMETRY_FIELDS, "state", system)
    input_fields = _fields(columns, system.input_names, INPUT_FIELDS, COMMAND_FIELDS, "input", system)
    try:
        opened, _ = bag_files(path)
        odom_t, odom, cmd_t, cmd = _read_topics(path, opened, state_topic, input_topic)
        X = np.column_stack([odom[f] for f in state_fields])
        U = np.column_stack([cmd[f] for f in input_fields])
        angles = [i for i, f in enumerate(state_fields) if f == "yaw"]
        return align(odom_t, X, cmd_t, U, system.dt, angles, where=f"{path}")
    except InputFileError as exc:
        raise DataFileError(str(exc)) from None


#: the message definitions of a bag (``repr`` of its typestore's ``fielddefs``) -> a typestore of
#: them, built once per process: its generated deserialisers are kept from one read to the next
#: (``AnyReader`` builds a fresh typestore, and generates them again, every time it opens a bag)
_STORES: Dict[str, Any] = {}
_MAX_STORES = 8


def _typestore(fielddefs: Dict[str, Any]) -> Any:
    """The process's typestore of a bag's message definitions ``fielddefs`` (``_STORES``; the
    oldest of more than ``_MAX_STORES`` sets of definitions is dropped)."""
    from rosbags.typesys import Stores, get_typestore

    key = repr(sorted(fielddefs.items()))
    store = _STORES.pop(key, None)
    if store is None:
        store = get_typestore(Stores.EMPTY)
        store.register(fielddefs)
    _STORES[key] = store                   # the most recently used last
    while len(_STORES) > _MAX_STORES:
        del _STORES[next(iter(_STORES))]
    return store


@functools.lru_cache(maxsize=1)
def _default_typestore() -> Any:
    """ROS 2 Humble's message types, for a bag without definitions of its own (built once)."""
    from rosbags.typesys import Stores, get_typestore
    return get_typestore(Stores.ROS2_HUMBLE)


def _read_topics(path: Path, opened: Path, state_topic: str, input_topic: str):
    """(odometry times [ns], odometry fields, command times [ns], command fields) of the two
    topics; every failure an ``InputFileError``. The messages are deserialised by the process's
    typestore of the bag's definitions (``_typestore``)."""
    try:
        from rosbags.highlevel import AnyReader
    except ImportError:
        raise InputFileError(path, "reading ROS bags needs the rosbags library: pip install "
                             "'kcpmpc[bags]'") from None
    try:
        with AnyReader([opened], default_typestore=_default_typestore()) as reader:
            by_topic: Dict[str, list] = {}
            for c in reader.connections:
                by_topic.setdefault(c.topic, []).append(c)
            for topic, role, types in ((state_topic, "--state-topic", (ODOMETRY,)),
                                       (input_topic, "--input-topic", TWIST_TYPES)):
                if topic not in by_topic:
                    raise InputFileError(path, f"no topic {topic!r} in the bag ({role}); its topics are "
                                         f"{', '.join(sorted(by_topic)) or 'none'}")
                for c in by_topic[topic]:
                    if c.msgtype not in types:
                        raise InputFileError(path, f"message type {c.msgtype}, {role} needs "
                                             f"{' or '.join(types)}", topic)
            count = sum(c.msgcount for t in (state_topic, input_topic) for c in by_topic[t])
            if count > MAX_BAG_MESSAGES:
                raise InputFileError(path, f"{count} messages on the two topics, more than the limit of "
                                     f"{MAX_BAG_MESSAGES}")
            odom: Dict[str, list] = {f: [] for f in ODOMETRY_FIELDS}
            cmd: Dict[str, list] = {f: [] for f in COMMAND_FIELDS}
            odom_t: List[int] = []
            cmd_t: List[int] = []
            quats: List[tuple] = []
            conns = by_topic[state_topic] + by_topic[input_topic]
            store = _typestore(reader.typestore.fielddefs)
            deserialize = store.deserialize_cdr if reader.is2 else store.deserialize_ros1
            for connection, stamp, raw in reader.messages(connections=conns):
                msg: Any = deserialize(raw, connection.msgtype)
                if connection.topic == state_topic:
                    p, q = msg.pose.pose.position, msg.pose.pose.orientation
                    v, w = msg.twist.twist.linear, msg.twist.twist.angular
                    odom_t.append(int(stamp))
                    for f, value in zip(("x", "y", "z", "vx", "vy", "vz", "wx", "wy", "wz"),
                                        (p.x, p.y, p.z, v.x, v.y, v.z, w.x, w.y, w.z)):
                        odom[f].append(value)
                    quats.append((q.x, q.y, q.z, q.w))
                else:
                    twist = msg.twist if connection.msgtype.endswith("TwistStamped") else msg
                    cmd_t.append(int(stamp))
                    for f, value in zip(COMMAND_FIELDS, (twist.linear.x, twist.linear.y, twist.linear.z,
                                                         twist.angular.x, twist.angular.y, twist.angular.z)):
                        cmd[f].append(value)
    except InputFileError:
        raise
    except Exception as exc:  # rosbags raises many types on a damaged bag or message
        raise InputFileError(path, f"not a readable ROS bag ({type(exc).__name__}: "
                             f"{one_line(str(exc))[:200]})") from None
    for topic, times in ((state_topic, odom_t), (input_topic, cmd_t)):
        if not times:
            raise InputFileError(path, "no messages", topic)
    states = {f: np.asarray(v, dtype=float) for f, v in odom.items() if f != "yaw"}
    commands = {f: np.asarray(v, dtype=float) for f, v in cmd.items()}
    for topic, arrays in ((state_topic, states), (input_topic, commands)):
        for f, a in arrays.items():
            bad = np.flatnonzero(~np.isfinite(a))
            if bad.size:
                raise InputFileError(path, f"message {bad[0]}: must be a finite number, got {a[bad[0]]}",
                                     f"{topic}.{f}")
    q = np.asarray(quats, dtype=float)
    bad = np.flatnonzero(~np.all(np.isfinite(q), axis=1))
    if bad.size:
        raise InputFileError(path, f"message {bad[0]}: the orientation must be finite numbers",
                             f"{state_topic}.orientation")
    scale = np.max(np.abs(q), axis=1)   # scaled first: the norm of huge components would overflow
    bad = np.flatnonzero(scale == 0)
    if bad.size:
        raise InputFileError(path, f"message {bad[0]}: the orientation is the zero quaternion",
                             f"{state_topic}.orientation")
    q = q / scale[:, None]
    q /= np.linalg.norm(q, axis=1, keepdims=True)   # the yaw of the rotation it stands for
    states["yaw"] = quaternion_yaw(q[:, 0], q[:, 1], q[:, 2], q[:, 3])
    return np.asarray(odom_t, dtype=np.int64), states, np.asarray(cmd_t, dtype=np.int64), commands


def _ordered(t: np.ndarray, values: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
    """Messages in time order (a bag's files may interleave), a repeated stamp kept once (the last)."""
    order = np.argsort(t, kind="stable")
    t, values = t[order], values[order]
    keep = np.r_[t[1:] != t[:-1], True]
    return t[keep], values[keep]


def align(state_t: np.ndarray, states: np.ndarray, input_t: np.ndarray, inputs: np.ndarray, dt: float,
          angle_columns=(), where: str = "bag") -> Trajectories:
    """Episodes on the control period ``dt`` [s] from states stamped ``state_t`` and inputs
    stamped ``input_t`` (integer nanoseconds; module docstring: linear interpolation of the
    states, the angles in ``angle_columns`` unwrapped; zero-order hold on the inputs; episodes
    split at gaps of more than ``BAG_GAP_STEPS`` dt). A ``DataFileError`` when the two streams
    do not overlap in time or give no transition."""
    state_t, states = _ordered(np.asarray(state_t, dtype=np.int64), np.asarray(states, dtype=float))
    input_t, inputs = _ordered(np.asarray(input_t, dtype=np.int64), np.asarray(inputs, dtype=float))
    step = int(round(dt * 1e9))
    gap = BAG_GAP_STEPS * step
    if input_t[0] > state_t[-1] or state_t[0] > input_t[-1]:
        raise DataFileError(f"{where}: no overlap in time between the states ({_span(state_t)}) and the "
                            f"inputs ({_span(input_t)})")
    out = Trajectories()
    cuts = np.flatnonzero(np.diff(state_t) > gap) + 1
    for lo, hi in zip(np.r_[0, cuts], np.r_[cuts, len(state_t)]):
        t, x = state_t[lo:hi], states[lo:hi].copy()
        if len(angle_columns):
            x[:, list(angle_columns)] = np.unwrap(x[:, list(angle_columns)], axis=0)
        held_t = np.searchsorted(input_t, t, side="right") - 1   # the command held at each message
        with_command = (held_t >= 0) & (t - input_t[np.maximum(held_t, 0)] <= gap)
        if not with_command.any():
            continue
        start = int(t[int(np.argmax(with_command))])
        grid = start + step * np.arange((int(t[-1]) - start) // step + 1, dtype=np.int64)
        held = np.searchsorted(input_t, grid, side="right") - 1
        valid = (held >= 0) & (grid - input_t[np.maximum(held, 0)] <= gap)
        X = np.column_stack([np.interp(grid.astype(float) - t[0], (t - t[0]).astype(float), x[:, j])
                             for j in range(x.shape[1])])
        if len(angle_columns):
            a = list(angle_columns)
            X[:, a] = np.angle(np.exp(1j * X[:, a]))
        k = 0
        while k < len(grid) - 1:   # runs of grid points with a command, and a next state
            if not valid[k]:
                k += 1
                continue
            end = k
            while end + 1 < len(grid) - 1 and valid[end + 1]:
                end += 1
            out.append(X[k:end + 2], inputs[held[k:end + 1]])
            k = end + 1
    if out.n_episodes == 0:
        raise DataFileError(f"{where}: no transition: the states ({_span(state_t)}) and the inputs "
                            f"({_span(input_t)}) do not overlap by one control period of {dt:g} s")
    return out


def _span(t: np.ndarray) -> str:
    return f"{t[0] / 1e9:.9g} s to {t[-1] / 1e9:.9g} s"
