"""Scenarios: the navigation task of one run, read from the JSON format of
/work/shared/docs/scenario-format.md and checked against every rule there before anything runs.

Decisions the format leaves open, made here:
- ``max_steps`` must be a JSON integer: 400 is accepted, 400.0 and true are not.
- The start must be strictly clear of every obstacle (signed distance of the robot disc > 0 at
  t = 0; touching counts as a collision, since any tightening margin would make it infeasible),
  and inside the workspace with its disc (workspace signed distance >= 0, the box is closed).
- ``system`` keys other than ``name`` are the system constructor's parameters (``dt``,
  ``wheelbase``, ...), each a finite number; the input bounds belong in ``input_bounds``.
- A key repeated inside one JSON object is an error, like an unknown key.
NaN and Infinity literals (which Python's json accepts) and numbers too large for a float are
read as non-finite floats and rejected by the field that holds them, so the message names it.
"""
from __future__ import annotations

import inspect
import math
import re
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import Any, List, Sequence, Tuple

import numpy as np

from kcpmpc.core import names
from kcpmpc.core.files import InputFileError
from kcpmpc.core.formats import (MAX_OBSTACLES, MAX_SCENARIO_BYTES, MAX_SCENARIO_NESTING, MAX_TARGETS,  # noqa: F401
                                 MAX_VERTICES, check_scenario_limits, read_scenario_document)  # (the limits' names of docs/scenario-format.md)
from kcpmpc.world.obstacles import Obstacle, ObstacleSet, Workspace, obstacle_from_dict
from kcpmpc.world.systems import System, make_system, system_class, system_names
from kcpmpc.world.lidar import Lidar
from kcpmpc.world.footprint import Footprint
from kcpmpc.world.occupancy import OccupancyMap, map_from_dict
from kcpmpc.core.validation import (check_mpc_options, check_number, check_points, check_vector,
                                    did_you_mean, show)

__all__ = ["Scenario", "Disturbance", "ScenarioError", "parse_scenario", "load_scenario", "with_system",
           "example_path", "list_examples", "random_scenario", "dense_scenario", "DENSE_LAYOUTS",
           "noisy_car_scenario", "CAR_NOISE"]

EXAMPLES_DIR = names.EXAMPLES_DIR

_TOP_KEYS = ("name", "system", "start", "targets", "tolerance", "max_steps", "agent_radius",
             "input_bounds", "workspace", "disturbance", "obstacles", "lidar", "mpc", "map")
_REQUIRED = ("system", "start", "targets")

# limits, each refused with one line before any other work (docs/scenario-format.md, "Limits"),
# defined with the light reader of scenario files (``kcpmpc.core.formats``)
MAX_FILE_BYTES = MAX_SCENARIO_BYTES
MAX_NESTING = MAX_SCENARIO_NESTING


class ScenarioError(ValueError):
    """A scenario that breaks a rule of the format: one line naming the field and the problem."""

    def __init__(self, message: str, source: str | Path | None = None):
        self.message = " ".join(str(message).split())  # always one line
        self.source = None if source is None else str(source)
        super().__init__(self.message if self.source is None else f"{self.source}: {self.message}")


@dataclass(frozen=True, eq=False)
class Disturbance:
    """Gaussian noise on the true system: std of the additive state noise (n_x,) and of the
    noise on the applied input (n_u,). Zero means none."""

    process_std: np.ndarray
    input_std: np.ndarray

    @property
    def active(self) -> bool:
        return bool(np.any(self.process_std > 0) or np.any(self.input_std > 0))

    def to_dict(self) -> dict:
        return {"process_std": self.process_std.tolist(), "input_std": self.input_std.tolist()}


@dataclass(eq=False)
class Scenario:
    """One navigation task (scenario format): system, start state, ordered targets, obstacles.

    ``system`` is built from ``system_spec`` with ``input_bounds`` applied as its u_lower/u_upper.
    ``mpc``: the MPC settings the task sets (``kcpmpc.core.validation.MPC_OPTIONS``: horizon,
    weights, length scale), over the system's ``mpc_defaults``.
    Two scenarios are equal when they write the same ``to_dict()``.
    """

    name: str
    system: System
    system_spec: dict
    start: np.ndarray
    targets: np.ndarray
    tolerance: float = 0.1
    max_steps: int = 1000
    agent_radius: float = 0.0
    input_bounds: Tuple[np.ndarray, np.ndarray] | None = None
    workspace: Workspace | None = None
    disturbance: Disturbance | None = None
    obstacles: List[Obstacle] = field(default_factory=list)
    source: str | None = None
    lidar: Lidar | None = None  # the robot's simulated lidar ("lidar" block), for --obstacles lidar
    mpc: dict = field(default_factory=dict)
    occupancy: OccupancyMap | None = None  # the "map" block: an occupancy grid (kcpmpc.world.occupancy)
    footprint: Footprint | None = None  # a long robot's body (kcpmpc.world.footprint), else a disc

    def __post_init__(self):
        if self.disturbance is None:
            self.disturbance = Disturbance(np.zeros(self.system.n_x), np.zeros(self.system.n_u))

    @property
    def dt(self) -> float:
        return self.system.dt

    @property
    def start_position(self) -> np.ndarray:
        return self.system.position(self.start)

    @cached_property
    def obstacle_set(self) -> ObstacleSet:
        """The obstacles stacked for vectorised queries (``kcpmpc.world.obstacles.ObstacleSet``)."""
        return ObstacleSet(self.obstacles)

    def to_dict(self) -> dict:
        """The scenario in the file format; ``parse_scenario(s.to_dict()) == s``."""
        out = {"name": self.name, "system": dict(self.system_spec), "start": self.start.tolist(),
               "targets": self.targets.tolist(), "tolerance": self.tolerance,
               "max_steps": self.max_steps, "agent_radius": self.agent_radius}
        if self.input_bounds is not None:
            out["input_bounds"] = {"lower": self.input_bounds[0].tolist(),
                                   "upper": self.input_bounds[1].tolist()}
        if self.workspace is not None:
            out["workspace"] = self.workspace.to_dict()
        if self.disturbance is not None and self.disturbance.active:
            out["disturbance"] = self.disturbance.to_dict()
        out["obstacles"] = [ob.to_dict() for ob in self.obstacles]
        if self.lidar is not None:
            out["lidar"] = self.lidar.to_dict()
        if self.mpc:
            out["mpc"] = dict(self.mpc)
        if self.occupancy is not None:
            out["map"] = self.occupancy.to_dict()
        return out

    def __eq__(self, other) -> bool:
        return isinstance(other, Scenario) and self.to_dict() == other.to_dict()

    __hash__ = None  # type: ignore[assignment]


# -- validation helpers -------------------------------------------------------------------------
_FIELD = re.compile(r"^[A-Za-z_]\w*(\[\d+\])*:")


def _nested(path: str, exc: ValueError) -> ScenarioError:
    """Re-raise a "key: problem" ValueError from a constructor as "path.key: problem"."""
    msg = str(exc)
    return ScenarioError(f"{path}.{msg}" if _FIELD.match(msg) else f"{path}: {msg}")


def _check(fn, *args):
    """Run a checker (``kcpmpc.core.validation``), turning its ValueError into a ScenarioError."""
    try:
        return fn(*args)
    except ValueError as exc:
        raise ScenarioError(str(exc)) from None


def _keys(path: str, obj, allowed: Sequence[str], required: Sequence[str] = ()) -> dict:
    """``obj`` is an object whose keys are all in ``allowed`` and include ``required``."""
    where = path or "scenario"
    if not isinstance(obj, dict):
        raise ScenarioError(f"{where}: must be an object, got {show(obj)}")
    for key in obj:
        if key not in allowed:
            inside = f" in {path}" if path else ""
            raise ScenarioError(f"unknown key {key!r}{inside}{did_you_mean(key, allowed)}")
    for key in required:
        if key not in obj:
            raise ScenarioError(f"{path + '.' if path else ''}{key}: required")
    return obj


def _bounds(path: str, obj, n: int, what: str) -> Tuple[np.ndarray, np.ndarray]:
    _keys(path, obj, ("lower", "upper"), ("lower", "upper"))
    lower = _check(check_vector, f"{path}.lower", obj["lower"], n, what)
    upper = _check(check_vector, f"{path}.upper", obj["upper"], n, what)
    bad = np.flatnonzero(lower >= upper)
    if len(bad):
        i = int(bad[0])
        raise ScenarioError(f"{path}: needs lower < upper component by component, got "
                            f"lower[{i}] = {lower[i]:g} >= upper[{i}] = {upper[i]:g}")
    return lower, upper


def _number(path: str, value, minimum: float, strict: bool) -> float:
    number = _check(check_number, path, value)
    if number < minimum or (strict and number == minimum):
        raise ScenarioError(f"{path}: must be {'>' if strict else '>='} {minimum:g}, got {show(value)}")
    return number


def _build_system(spec, input_bounds) -> Tuple[System, dict]:
    """system: an object with a registered ``name``; other keys are that system's parameters."""
    if not isinstance(spec, dict):
        raise ScenarioError(f"system: must be an object, got {show(spec)}")
    if "name" not in spec:
        raise ScenarioError("system.name: required")
    name = spec["name"]
    if not isinstance(name, str) or name not in system_names():
        raise ScenarioError(f"system.name: unknown system {show(name)}; known systems: "
                            f"{', '.join(system_names())}")
    try:
        cls = system_class(name)
    except ValueError as exc:  # a broken plugin
        raise ScenarioError(f"system.name: {exc}") from None
    known = [p for p in inspect.signature(cls).parameters if p not in ("self", "u_lower", "u_upper")]
    params = {}
    for key, value in spec.items():
        if key == "name":
            continue
        if key not in known:
            hint = did_you_mean(key, known)
            extra = "; input bounds go in input_bounds" if key in ("u_lower", "u_upper") else ""
            raise ScenarioError(f"system.{key}: unknown parameter of system {name!r}{hint}; "
                                f"known: {', '.join(known)}{extra}")
        params[key] = _check(check_number, f"system.{key}", value)
    if "dt" in params:
        _number("system.dt", params["dt"], 0.0, strict=True)
    bounds = {} if input_bounds is None else {"u_lower": input_bounds[0], "u_upper": input_bounds[1]}
    try:
        system = make_system(name, **params, **bounds)
    except ValueError as exc:  # a parameter the system's own checks reject, e.g. wheelbase <= 0
        msg = str(exc)   # "wheelbase: must be > 0, ..." (kcpmpc.core.validation) names the parameter
        key = next((k for k in params if msg.startswith(k + ": ")), None)
        raise ScenarioError(f"system.{msg}" if key else f"system: {msg}") from None
    return system, dict(spec)


def parse_scenario(data: dict, source: str | Path | None = None) -> Scenario:
    """Validate a scenario object against every rule of the format and build the ``Scenario``.

    Raises ``ScenarioError`` (a ``ValueError``) with one line naming the offending field.
    """
    try:
        return _parse(data, None if source is None else str(source))
    except ScenarioError as exc:
        if source is None or exc.source is not None:
            raise
        raise ScenarioError(exc.message, source) from None


def _parse(data, source) -> Scenario:
    if not isinstance(data, dict):
        raise ScenarioError(f"scenario: must be one JSON object, got {show(data)}")
    try:
        check_scenario_limits(data)
    except InputFileError as exc:
        raise ScenarioError(exc.message) from None
    _keys("", data, _TOP_KEYS, _REQUIRED)

    name = data.get("name", Path(source).stem if source else "scenario")
    if not isinstance(name, str):
        raise ScenarioError(f"name: must be a string, got {show(name)}")

    # the input dimension comes from the system, so read the system's name first
    sys_name = data["system"].get("name") if isinstance(data["system"], dict) else None
    try:
        n_u = len(system_class(sys_name).input_names) if isinstance(sys_name, str) else None
    except ValueError:  # reported by _build_system, naming the field
        n_u = None
    input_bounds = None
    if "input_bounds" in data and n_u is not None:
        input_bounds = _bounds("input_bounds", data["input_bounds"], n_u, f" ({sys_name} inputs)")
    system, spec = _build_system(data["system"], input_bounds)
    n_x, n_u = system.n_x, system.n_u

    start = _check(check_vector, "start", data["start"], n_x, f" ({system.name} state)")
    targets = _check(check_points, "targets", data["targets"], 1)
    tolerance = _number("tolerance", data.get("tolerance", 0.1), 0.0, strict=True)
    max_steps = data.get("max_steps", 1000)
    max_steps = _check(lambda name, v: check_number(name, v, integer=True, at_least=1), "max_steps", max_steps)
    agent_radius = _number("agent_radius", data.get("agent_radius", 0.0), 0.0, strict=False)

    workspace = None
    if "workspace" in data:
        workspace = Workspace(*_bounds("workspace", data["workspace"], 2, " (x, y)"))

    disturbance = None
    if "disturbance" in data:
        d = _keys("disturbance", data["disturbance"], ("process_std", "input_std"))
        stds = []
        for key, n, what in (("process_std", n_x, "state"), ("input_std", n_u, "input")):
            std = _check(check_vector, f"disturbance.{key}", d.get(key, [0.0] * n), n,
                         f" (one per {system.name} {what})")
            if np.any(std < 0):
                i = int(np.flatnonzero(std < 0)[0])
                raise ScenarioError(f"disturbance.{key}[{i}]: must be >= 0, got {std[i]:g}")
            stds.append(std)
        disturbance = Disturbance(*stds)

    raw = data.get("obstacles", [])
    if not isinstance(raw, list):
        raise ScenarioError(f"obstacles: must be a list, got {show(raw)}")
    obstacles = []
    for i, item in enumerate(raw):
        try:
            obstacles.append(obstacle_from_dict(item))
        except ValueError as exc:
            raise _nested(f"obstacles[{i}]", exc) from None

    lidar = None
    if "lidar" in data:
        try:
            lidar = Lidar.from_dict(data["lidar"])
        except ValueError as exc:
            raise ScenarioError(str(exc)) from None

    occupancy = None
    if "map" in data:   # paths relative to the scenario file's folder
        try:
            occupancy = map_from_dict(data["map"], Path(source).parent if source else None)
        except ValueError as exc:
            raise ScenarioError(str(exc)) from None

    position = system.position(start)
    if occupancy is not None:
        clearance = float(occupancy.signed_distance(position[None])[0]) - agent_radius
        if clearance <= 0.0:
            raise ScenarioError(f"start: position {position.tolist()} is not clear of the map's blocked "
                                f"cells by agent_radius {agent_radius:g} (distance {clearance + agent_radius:.4g})")
    for i, ob in enumerate(obstacles):
        clearance = ob.signed_distance(position, 0.0, agent_radius)
        if clearance <= 0.0:
            raise ScenarioError(f"start: position {position.tolist()} is not clear of obstacles[{i}] "
                                f"by agent_radius {agent_radius:g} (signed distance {clearance:.4g})")
    if workspace is not None and workspace.signed_distance(position, agent_radius) < 0.0:
        raise ScenarioError(f"start: position {position.tolist()} is outside the workspace "
                            f"(with agent_radius {agent_radius:g})")

    mpc = _check(check_mpc_options, "mpc", data.get("mpc", {}))
    return Scenario(name=name, system=system, system_spec=spec, start=start, targets=targets,
                    tolerance=tolerance, max_steps=int(max_steps), agent_radius=agent_radius,
                    input_bounds=input_bounds, workspace=workspace, disturbance=disturbance,
                    obstacles=obstacles, source=source, lidar=lidar, mpc=mpc,
                    occupancy=occupancy)


def with_system(scenario: Scenario, name: str, **params) -> Tuple[Scenario, List[str]]:
    """The task of ``scenario`` for another robot, the system ``name`` built with ``params``,
    and notes on what could not be carried over (one line each).

    The start is mapped onto the new robot's state: its position (``position_indices``) and
    heading (``heading_index``, else its first angle) are the old start's position and heading
    (0 when the old robot has none); every other state starts at rest (0). The disturbance keeps
    the position's and heading's process noise; other states and the inputs get none. The
    scenario's input bounds belong to the old robot and are dropped (the new one's own bounds
    apply; ``u_lower`` / ``u_upper`` in ``params`` become the new input bounds). Targets,
    obstacles, workspace, radius, limits and ``mpc`` settings are kept; the control period is
    the scenario's unless ``params`` give ``dt``. The result is checked as a scenario file is
    (``parse_scenario``)."""
    old, notes = scenario.system, []
    params = {"dt": old.dt, **params}  # the task's control period unless given
    try:
        new = make_system(name, **params)
    except ValueError as exc:
        raise ScenarioError(str(exc)) from None

    def heading(system: System):
        if system.heading_index is not None:
            return system.heading_index
        return system.angle_indices[0] if system.angle_indices else None

    start = np.zeros(new.n_x)
    start[list(new.position_indices)] = scenario.start_position
    h_old, h_new = heading(old), heading(new)
    if h_new is not None and h_old is not None:
        start[h_new] = scenario.start[h_old]
    noise = scenario.disturbance
    data = scenario.to_dict()
    data.pop("input_bounds", None)
    if scenario.input_bounds is not None:
        notes.append(f"the scenario's input bounds for {old.name} are dropped; {new.name}'s own apply")
    if noise is not None and noise.active:
        process = np.zeros(new.n_x)
        process[list(new.position_indices)] = noise.process_std[list(old.position_indices)]
        if h_new is not None and h_old is not None:
            process[h_new] = noise.process_std[h_old]
        data["disturbance"] = {"process_std": process.tolist(), "input_std": [0.0] * new.n_u}
        if np.any(noise.input_std > 0):
            notes.append(f"the scenario's input noise on {old.name}'s inputs is dropped")
    bounds = ("u_lower", "u_upper")
    data["system"] = {"name": name, **{k: v for k, v in params.items() if k not in bounds}}
    if any(k in params for k in bounds):  # given as parameters: the scenario's input_bounds
        data["input_bounds"] = {"lower": new.u_lower.tolist(), "upper": new.u_upper.tolist()}
    data["start"] = start.tolist()
    return parse_scenario(data, source=scenario.source), notes


# -- files ----------------------------------------------------------------------------------------
def load_scenario(path: str | Path, document: Any = None) -> Scenario:
    """Read and validate a scenario file; any problem is a one-line ``ScenarioError``. The size
    and the nesting are checked before the JSON is parsed, the limits after
    (``kcpmpc.core.formats.read_scenario_document``); ``document``: that function's result for
    this file, if already read."""
    path = Path(path)
    if document is None:
        try:
            document = read_scenario_document(path)
        except InputFileError as exc:
            raise ScenarioError(exc.message, path) from None
    return parse_scenario(document, source=path)


def list_examples() -> List[str]:
    """Names of the example scenarios shipped in kcpmpc/examples (without .json)."""
    return names.shipped_names(EXAMPLES_DIR, ".json")


def example_path(name: str) -> Path:
    """Path of a shipped example scenario by name (``"gap"`` or ``"gap.json"``)."""
    stem = name[:-5] if name.endswith(".json") else name
    path = EXAMPLES_DIR / f"{stem}.json"
    if not path.is_file():
        raise ValueError(f"unknown example {name!r}{did_you_mean(stem, list_examples())}; "
                         f"examples: {', '.join(list_examples())}")
    return path


# -- random tasks ---------------------------------------------------------------------------------
def _count(rng: np.random.Generator, n, label: str) -> int:
    lo, hi = (n, n) if isinstance(n, (int, np.integer)) else n
    if not 0 <= lo <= hi:
        raise ValueError(f"{label}: needs 0 <= low <= high, got {n!r}")
    return int(rng.integers(lo, hi + 1))


def _random_shape(rng: np.random.Generator, center: np.ndarray) -> dict:
    """A circle (radius 0.15-0.4 m) or a small convex polygon (3-6 vertices, 0.15-0.35 m)."""
    if rng.random() < 0.6:
        return {"shape": "circle", "center": center.tolist(), "radius": float(rng.uniform(0.15, 0.4))}
    k = int(rng.integers(3, 7))
    angles = 2 * np.pi * (np.arange(k) + rng.uniform(-0.3, 0.3, k)) / k  # spread: stays convex
    ring = rng.uniform(0.15, 0.35) * np.stack([np.cos(angles), np.sin(angles)], axis=1)
    tilt = rng.uniform(0, np.pi)
    rot = np.array([[np.cos(tilt), -np.sin(tilt)], [np.sin(tilt), np.cos(tilt)]])
    vertices = (ring * [1.0, rng.uniform(0.5, 1.0)]) @ rot.T + center  # affine: still convex
    return {"shape": "polygon", "vertices": vertices.round(4).tolist()}


#: the box (lower, upper) random tasks are drawn in when no workspace is given [m]
DEFAULT_BOX = ((-3.0, -3.0), (3.0, 3.0))


def random_scenario(rng, system: str = "unicycle", n_obstacles=(2, 5), moving: bool = True,
                    dt: float = 0.1, disturbance: dict | None = None,
                    workspace=DEFAULT_BOX, n_targets=(1, 3),
                    agent_radius: float = 0.0, margin: float = 0.3,
                    turning_radius: float = 0.0) -> Scenario:
    """A random valid task, for closed-loop conformal calibration and benchmarks.

    Start (random heading) and ordered targets (>= 1 m apart) are drawn in the workspace (the
    default box if None), then obstacles by rejection: circles and small convex polygons, half
    of them moving back and forth (0.05-0.3 m/s, ``reverse_every`` 2-6 s) when ``moving``. Every
    obstacle keeps ``margin`` + ``agent_radius`` from the start and every target over its whole
    swept region; one that cannot be placed in 200 tries is left out. ``n_obstacles`` and
    ``n_targets`` are counts or inclusive (low, high) ranges; ``disturbance`` is the format's
    object. Deterministic for a given ``rng`` (a numpy Generator or a seed).

    ``turning_radius`` R > 0 (a car-like robot, ``System.turning_radius``) makes the task one it
    can drive: the start keeps R more from the workspace boundary and every obstacle keeps R more
    from the start (room for a turn of radius R), the start heading is within 90 degrees of the
    bearing to the first target (no manoeuvre needed to set off), and consecutive targets are at
    least 2R apart (no target inside the turning circle of the previous one).
    """
    rng = np.random.default_rng(rng)
    box = np.array(workspace if workspace is not None else DEFAULT_BOX, dtype=float)
    lo, hi = box[0], box[1]
    sys_cls = system_class(system)

    def inner(m: float) -> np.ndarray:  # a uniform point at least m inside the box
        return rng.uniform(lo + m, hi - m)

    turn = float(turning_radius) if math.isfinite(turning_radius) else 0.0
    start_pos = inner(0.4 + agent_radius + turn)
    points: Any = [start_pos]
    for _ in range(_count(rng, n_targets, "n_targets")):
        for _ in range(200):
            p = inner(0.3 + agent_radius)
            if np.linalg.norm(p - points[-1]) >= max(1.0, 2.0 * turn):
                break
        points.append(p)
    points = np.array(points)

    obstacles = []
    for _ in range(_count(rng, n_obstacles, "n_obstacles")):
        for _ in range(200):
            d = _random_shape(rng, inner(0.2))
            if moving and rng.random() < 0.5:
                heading = rng.uniform(-np.pi, np.pi)
                speed = rng.uniform(0.05, 0.3)
                d["velocity"] = [speed * math.cos(heading), speed * math.sin(heading)]
                d["reverse_every"] = float(rng.uniform(2.0, 6.0))
            ob = obstacle_from_dict(d)
            sweep = np.linspace(0.0, ob.reverse_every or 0.0, 41)  # the triangle wave's full range
            step = float(np.linalg.norm(ob.velocity)) * (sweep[1] - sweep[0]) if ob.moving else 0.0
            keep = np.full(len(points), margin + agent_radius)
            keep[0] += turn  # room to turn at the start
            clear = (ob.signed_distance(points[:, None, :], sweep[None, :]).min(axis=1) - keep).min()
            if clear - step / 2 >= 0.0:  # sampling the sweep misses <= step/2
                obstacles.append(d)
                break

    sys_probe = sys_cls(dt=dt)
    start = np.zeros(sys_probe.n_x)
    start[list(sys_probe.position_indices)] = start_pos
    if sys_probe.angle_indices:
        bearing = math.atan2(*(points[1] - points[0])[::-1]) if turn > 0 and len(points) > 1 else 0.0
        start[sys_probe.angle_indices[0]] = (bearing + rng.uniform(-np.pi / 2, np.pi / 2) if turn > 0
                                             else rng.uniform(-np.pi, np.pi))
    path = float(np.linalg.norm(np.diff(points, axis=0), axis=1).sum())
    data = {"name": f"random-{int(rng.integers(10**9))}", "system": {"name": system, "dt": dt},
            "start": start.tolist(), "targets": points[1:].tolist(),
            "max_steps": int(math.ceil((path / 0.25 + 10.0 * len(points)) / dt)),
            "agent_radius": agent_radius, "obstacles": obstacles}
    if workspace is not None:
        data["workspace"] = {"lower": lo.tolist(), "upper": hi.tolist()}
    if disturbance is not None:
        data["disturbance"] = disturbance
    return parse_scenario(data)


#: the disturbance of ``noisy_car_scenario``: process std on (x, y, heading, speed), input std
#: on (acceleration, steering)
CAR_NOISE = {"process_std": [0.005, 0.005, 0.005, 0.01], "input_std": [0.05, 0.02]}


def noisy_car_scenario(rng, n_obstacles=3, n_targets=2, workspace=((-3.0, -3.0), (3.0, 3.0)),
                       disturbance: dict | None = None) -> Scenario:
    """A random noisy car-like task: the kinematic bicycle (wheelbase 0.3 m, dt 0.1 s) with
    ``CAR_NOISE`` (or ``disturbance``), ``n_targets`` targets across the 6 x 6 m ``workspace``,
    ``n_obstacles`` random obstacles of which about half move (``random_scenario``), drawn for the
    car's turning radius (room to turn at the start, a start heading toward the first target)."""
    car = system_class("bicycle")(dt=0.1)
    return random_scenario(rng, system="bicycle", n_obstacles=n_obstacles, moving=True, dt=car.dt,
                           disturbance=CAR_NOISE if disturbance is None else disturbance,
                           workspace=workspace, n_targets=n_targets,
                           turning_radius=car.turning_radius)


DENSE_LAYOUTS = ("grid", "scatter")


def _sweep_samples(ob: Obstacle, n: int = 21) -> np.ndarray:
    """Times covering a back-and-forth obstacle's whole range (one time for a static one)."""
    return np.linspace(0.0, float(ob.reverse_every or 0.0), n) if ob.moving else np.zeros(1)


def dense_scenario(rng, system: str = "unicycle", layout: str = "grid", n_obstacles=(30, 100),
                   lane=(2.0, 4.0), agent_radius: float = 0.1, moving: float = 0.0,
                   dt: float = 0.1, workspace=((-4.0, -4.0), (4.0, 4.0)),
                   disturbance: dict | None = None) -> Scenario:
    """A random dense field of small circles with lanes between them, to cross from left to right.

    ``layout`` "grid": an aligned grid of circles (radius 0.05-0.15 m) whose lanes (the gaps
    between neighbouring circles) are ``lane`` robot widths (2 * ``agent_radius``; a (low, high)
    range is drawn once per field), as many columns and rows as fit in the field region
    x in [-3, 3] (of the default box), capped at ``n_obstacles``' upper end. "scatter": circles
    placed by rejection, each keeping ``lane`` robot widths (drawn per circle; a pair keeps the
    larger) from every other over their whole sweeps, until ``n_obstacles`` (drawn in the
    range) are placed or 4000 tries fail. A share ``moving`` of the circles moves back and forth
    (0.05-0.15 m/s) about its place, over a quarter of its lane in a grid (two neighbours keep
    three quarters of the lane) and half of it in a scatter. The start (heading within 90
    degrees of +x) is left of the field and the target right of it, both 0.3 m + radius clear of
    every sweep. Deterministic for a given ``rng`` (a numpy Generator or a seed).
    """
    rng = np.random.default_rng(rng)
    if layout not in DENSE_LAYOUTS:
        raise ValueError(f"layout: must be one of {DENSE_LAYOUTS}, got {layout!r}")
    sys_cls = system_class(system)
    if not 0.0 <= moving <= 1.0:
        raise ValueError(f"moving: must be a share in [0, 1], got {moving!r}")
    lo, hi = np.array(workspace, dtype=float)
    width = 2.0 * agent_radius if agent_radius > 0 else 0.1
    n_lo, n_hi = (n_obstacles, n_obstacles) if isinstance(n_obstacles, (int, np.integer)) else n_obstacles
    lane_lo, lane_hi = (lane, lane) if isinstance(lane, (int, float)) else lane
    field_lo = np.array([lo[0] + 1.0, lo[1] + 0.2])  # a free column at each side for start and target
    field_hi = np.array([hi[0] - 1.0, hi[1] - 0.2])
    span = field_hi - field_lo

    def moving_spec(center, radius, gap):
        d = {"shape": "circle", "center": [float(c) for c in center], "radius": float(radius)}
        if rng.random() < moving:
            heading, speed = rng.uniform(-np.pi, np.pi), rng.uniform(0.05, 0.15)
            d["velocity"] = [speed * math.cos(heading), speed * math.sin(heading)]
            d["reverse_every"] = float(0.5 * gap / speed)
            d["center"] = (np.asarray(center) - 0.25 * gap * np.array([math.cos(heading), math.sin(heading)])).tolist()
        return d

    specs = []
    if layout == "grid":
        gap = float(rng.uniform(lane_lo, lane_hi)) * width
        radius = float(rng.uniform(0.05, 0.15))
        step = 2 * radius + gap
        nx, ny = (np.floor((span - 2 * radius) / step).astype(int) + 1)
        nx = min(nx, n_hi)
        ny = min(ny, max(1, n_hi // nx))
        extent = (np.array([nx, ny]) - 1) * step
        origin = field_lo + radius + rng.uniform(0, 1, 2) * (span - 2 * radius - extent)
        for i in range(nx):
            for j in range(ny):
                # a moving circle keeps half a lane to its neighbours over its sweep
                specs.append(moving_spec(origin + step * np.array([i, j]), radius, gap / 2))
    else:
        target_count = _count(rng, (n_lo, n_hi), "n_obstacles")
        placed: List[Tuple[Obstacle, float]] = []  # (obstacle, gap)
        for _ in range(4000):
            if len(specs) == target_count:
                break
            radius = float(rng.uniform(0.05, 0.15))
            gap = float(rng.uniform(lane_lo, lane_hi)) * width
            center = rng.uniform(field_lo + radius, field_hi - radius)
            d = moving_spec(center, radius, gap)
            ob = obstacle_from_dict(d)
            ts = _sweep_samples(ob)
            ok = True
            for other, other_gap in placed:
                tt = _sweep_samples(other)
                # the closest approach of the two sweeps, over every pair of their times
                c1, c2 = ob.center_at(ts)[:, None, :], other.center_at(tt)[None, :, :]
                clear = np.linalg.norm(c1 - c2, axis=-1).min() - ob.bounding[1] - other.bounding[1]
                if clear < max(gap, other_gap):
                    ok = False
                    break
            if ok:
                specs.append(d)
                placed.append((ob, gap))

    sys_probe = sys_cls(dt=dt)
    obstacles = [obstacle_from_dict(d) for d in specs]

    def clear_point(x: float) -> np.ndarray:
        for _ in range(200):
            p = np.array([x, rng.uniform(lo[1] + 0.5, hi[1] - 0.5)])
            if all(ob.signed_distance(p[None, None, :], _sweep_samples(ob)[None, :]).min()
                   >= 0.3 + agent_radius for ob in obstacles):
                return p
        raise ValueError("dense_scenario: no clear start or target point found")

    start_pos, target = clear_point(lo[0] + 0.5), clear_point(hi[0] - 0.5)
    start = np.zeros(sys_probe.n_x)
    start[list(sys_probe.position_indices)] = start_pos
    if sys_probe.angle_indices:
        start[sys_probe.angle_indices[0]] = rng.uniform(-np.pi / 2, np.pi / 2)
    path = float(np.linalg.norm(target - start_pos))
    data = {"name": f"dense-{layout}-{int(rng.integers(10**9))}", "system": {"name": system, "dt": dt},
            "start": start.tolist(), "targets": [target.tolist()], "tolerance": 0.15,
            "max_steps": int(math.ceil((2.0 * path / 0.25 + 20.0) / dt)),
            "agent_radius": agent_radius, "workspace": {"lower": lo.tolist(), "upper": hi.tolist()},
            "obstacles": specs}
    if disturbance is not None:
        data["disturbance"] = disturbance
    return parse_scenario(data)
