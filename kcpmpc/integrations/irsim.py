"""IR-SIM worlds as an external plant (``pip install 'kcpmpc[irsim]'``).

IR-SIM (https://github.com/hanruihua/ir-sim, MIT) describes a world in YAML: a box, robots
(kinematics ``diff``, ``acker``, ``omni`` with ``vel_min``/``vel_max`` and acceleration limits
``acce``), obstacles (``circle``, ``rectangle``, ``polygon``, ``linestring``; static, or moving under a behaviour
such as ``dash`` toward a goal or ``rvo``) and its own collision checking. This module reads such a
file *through IR-SIM itself* (so every IR-SIM default and distribution applies) into kcpmpc's
objects, and drives IR-SIM as a ``kcpmpc.core.protocols.Plant``:

* the robot (the first one of the file) is a disc about its state point (the smallest one that
  contains its shape), its input bounds are ``vel_min``/``vel_max``, its goals the targets with
  ``goal_threshold`` as the tolerance, the world box the workspace, its step time the control
  period; IR-SIM clips every command to the acceleration window ``velocity +- acce * dt`` itself;
* every obstacle that can collide (not ``unobstructed``) is measured at every step from IR-SIM's
  state: circles as ``Circle``, rectangles (with their rotation) and polygons as ``Polygon`` (the
  convex hull), linestrings (walls) as ``Wall`` of thickness 0 (IR-SIM collides with the line
  itself), with the velocity IR-SIM reports (``velocity_xy``), never read from a behaviour's
  code. A world's ``obstacle_map`` (an image, or a generator such as ``perlin``) is read as IR-SIM
  built it into an ``OccupancyMap`` (``IRSimWorld.occupancy``), not as one obstacle. An obstacle that moves and can turn (``diff``/``acker`` kinematics) changes its outline
  over the MPC's horizon, so the controller sees its smallest enclosing disc instead;
* a step collides when IR-SIM's collision flag is set or the exact clearance of the robot disc
  to an obstacle's current shape (or to the world box) is negative.

The robot's equations are never used: kcpmpc learns its model from data recorded by driving the
IR-SIM robot (``record_data``). IR-SIM is imported only when one of these functions runs.
"""
from __future__ import annotations

import copy
import gc
import hashlib
import json
import logging
import math
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Dict, List, Optional, Tuple

import numpy as np

from ..models import (RandomInputs, Trajectories, ackermann_inputs, rate_limited_acker_inputs,
                      rate_limited_diff_inputs, record_episode, register_input_dictionary, unicycle_inputs)
from ..world import (MAX_MAP_CELLS, Footprint, OccupancyMap, Circle, Obstacle, Polygon, Wall, Workspace, min_signed_distance, Scenario, System,
                     steering_radius)
from ..core import InputFileError, LaserScan, check_number
from ..core import names
from ..core.formats import read_world_document

__all__ = ["IRSimError", "require_irsim", "IRSimSystem", "irsim_system", "IRSimWorld", "load_world",
           "world_from_dict", "list_worlds", "is_world", "world_path", "IRSimPlant", "record_data", "random_world_spec", "replayed_obstacles",
           "KINEMATICS"]

MISSING = "IR-SIM is not installed; install the extra: pip install 'kcpmpc[irsim]'"
START_OVERLAP_CELLS = 0.5  # a start may overlap a map by this many cells (``_check_start_on_map``)
_TOUCH = 1e-9  # m: a gap this small is contact (rounding of the map's cell coordinates)
log = logging.getLogger(__name__)

#: state names, input names, angle components of the IR-SIM kinematics kcpmpc controls, and
#: the components of IR-SIM's velocity that are not already in its state
KINEMATICS: Dict[str, Tuple[Tuple[str, ...], Tuple[str, ...], Tuple[int, ...], Tuple[int, ...]]] = {
    "diff": (("x", "y", "theta"), ("v", "omega"), (2,), (0, 1)),
    "omni": (("x", "y", "theta"), ("v_forward", "v_lateral"), (2,), (0, 1)),
    "acker": (("x", "y", "theta", "steer_angle"), ("v", "steer"), (2, 3), (0,)),
}
#: the translational inputs of each kinematics (those that move the position; braking_distance)
_TRANSLATIONAL = {"diff": (0,), "acker": (0,), "omni": (0, 1)}
_TURNING = ("diff", "acker", "omni_angular")  # obstacle kinematics whose outline can rotate
#: angles that follow a command at a bounded rate under ``acce`` (a car's steering, within
#: vel_max < pi/2 so it never wraps): with the velocity in the state the lift keeps them as
#: numbers, since cos/sin of the clipped next value are not features of (x, u)
_RATE_LIMITED_ANGLES = {"acker": (3,)}


class IRSimError(ValueError):
    """A world kcpmpc cannot use, or IR-SIM missing: one line naming the problem."""

    def __init__(self, message: str):
        super().__init__(" ".join(str(message).split()))


def require_irsim():
    """The ``irsim`` module, or ``IRSimError`` with the install command."""
    import contextlib
    import io

    import matplotlib
    backend = matplotlib.get_backend()
    try:
        # IR-SIM's import probes GUI backends, printing each failure, and switches to the first
        # that loads: kcpmpc draws on its own figures, so the probe is silenced and undone
        with contextlib.redirect_stdout(io.StringIO()):
            import irsim
    except ImportError:
        raise IRSimError(MISSING) from None
    if matplotlib.get_backend() != backend:
        matplotlib.use(backend)
    return irsim


# -- the robot as a kcpmpc System whose equations are unknown --------------------------------------
class IRSimSystem(System):
    """An IR-SIM robot seen from kcpmpc: sizes, control period, input bounds, which components
    are the position and which are angles. The dynamics are IR-SIM's and unknown here (neither
    ``step`` nor ``dynamics`` is defined, ``kcpmpc.world.systems``): the model is learned from recorded data and the closed loop runs on ``IRSimPlant``.
    ``irsim_system(kinematics, velocity_state)`` gives the class of one layout.

    The state is IR-SIM's robot state and, with ``velocity_state`` (a robot with acceleration
    limits), the velocity IR-SIM last drove it with: under ``acce`` the motion of a step depends
    on the previous velocity as well as on the command (IR-SIM clips the command to
    ``velocity +- acce * dt``), so a model without it cannot predict a speed change.
    """

    kinematics = "diff"
    velocity_components: Tuple[int, ...] = ()

    def __init__(self, dt: float = 0.1, u_lower=None, u_upper=None, box_lower=(-5.0, -5.0),
                 box_upper=(5.0, 5.0), spec_hash: str = "", wheelbase: float = 0.0,
                 acce: Optional[Tuple[float, ...]] = None):
        self.acce = None if acce is None else tuple(float(a) for a in acce)
        self.box_lower, self.box_upper = tuple(map(float, box_lower)), tuple(map(float, box_upper))
        self.spec_hash = spec_hash
        self.wheelbase = check_number("wheelbase", wheelbase, at_least=0)
        super().__init__(dt, u_lower, u_upper)
        lo = [self.box_lower[0], self.box_lower[1], -math.pi]
        hi = [self.box_upper[0], self.box_upper[1], math.pi]
        if self.kinematics == "acker":
            lo.append(float(self.u_lower[1]))
            hi.append(float(self.u_upper[1]))
        lo += [float(self.u_lower[i]) for i in self.velocity_components]
        hi += [float(self.u_upper[i]) for i in self.velocity_components]
        self.sample_lower, self.sample_upper = tuple(lo), tuple(hi)

    @property
    def input_rate_limits(self) -> Dict[str, float]:  # type: ignore[override]
        """IR-SIM's acceleration limits ``acce`` as the inputs' rate limits (the finite ones):
        the MPC plans no change of command faster than IR-SIM lets the velocity follow."""
        if self.acce is None:
            return {}
        return {name: a for name, a in zip(self.input_names, self.acce) if math.isfinite(a)}

    @property
    def lift_dim(self) -> int:
        """The default lift dimension: 11 as for the built-in systems, 20 with the velocity in
        the state (its products with cos/sin of the heading take 10 to 12 features)."""
        return 20 if self.velocity_components else 11

    @property
    def turning_radius(self) -> float:
        """A car's (``acker``, steering mode ``steer``): wheelbase / tan of its steering bound
        (``vel_max``/``vel_min`` of the steering input); 0 for the others."""
        if self.kinematics != "acker":
            return 0.0
        return steering_radius(self.wheelbase, min(-float(self.u_lower[1]), float(self.u_upper[1])))

    @property
    def speed_range(self) -> Optional[Tuple[float, float]]:
        """A car's linear velocity bounds (the others: None)."""
        if self.kinematics != "acker":
            return None
        return float(self.u_lower[0]), float(self.u_upper[0])



_CLASSES: Dict[Tuple[str, bool], type] = {}
#: the lifted input of each layout (kinematics, velocity in the state), ``kcpmpc.models.lifting``
_INPUT_DICTIONARIES = {("diff", False): unicycle_inputs, ("diff", True): rate_limited_diff_inputs,
                       ("acker", False): ackermann_inputs, ("acker", True): rate_limited_acker_inputs}


def irsim_system(kinematics: str, velocity_state: bool = False) -> type:
    """The ``IRSimSystem`` subclass of one IR-SIM kinematics, with or without the velocity in
    the state (named ``irsim-diff``, ``irsim-diff-v``, ...)."""
    if kinematics not in KINEMATICS:
        raise IRSimError(f"robot kinematics {kinematics!r} is not supported; kcpmpc controls "
                         f"{', '.join(KINEMATICS)}")
    key = (kinematics, bool(velocity_state))
    if key not in _CLASSES:
        names, inputs, angles, vel = KINEMATICS[kinematics]
        vel = vel if velocity_state else ()
        if vel:
            angles = tuple(a for a in angles if a not in _RATE_LIMITED_ANGLES.get(kinematics, ()))
        attrs = {"name": f"irsim-{kinematics}" + ("-v" if vel else ""), "kinematics": kinematics,
                 "velocity_components": vel, "input_names": inputs, "angle_indices": angles,
                 "state_names": names + tuple(f"applied_{inputs[i]}" for i in vel),
                 "position_indices": (0, 1), "heading_index": 2, "default_u_lower": (-1.0, -1.0),
                 "default_u_upper": (1.0, 1.0)}
        cls = type(f"IRSim{kinematics.capitalize()}{'V' if vel else ''}", (IRSimSystem,), attrs)
        factory = _INPUT_DICTIONARIES.get((kinematics, bool(vel)))
        if factory is not None:  # the lifted input goes with the class, not with its name
            register_input_dictionary(cls, factory)
        _CLASSES[key] = cls
    return _CLASSES[key]


# -- worlds ------------------------------------------------------------------------------------------
@dataclass(eq=False)
class IRSimWorld:
    """One IR-SIM world file read into kcpmpc's terms (see the module docstring)."""

    name: str
    path: Path
    spec: dict                     # the YAML as read (after the optional ``irsim`` key)
    kinematics: str
    system: IRSimSystem
    start: np.ndarray              # kcpmpc state at t = 0
    targets: np.ndarray            # (K, 2), IR-SIM's goal queue
    tolerance: float               # goal_threshold
    radius: float                  # bounding disc of the robot about its state point
    acce: np.ndarray               # (n_u,) acceleration limits (inf: none)
    workspace: Workspace
    obstacles: List[Obstacle]      # as measured at t = 0
    max_steps: int
    irsim_version: str = ""
    robot_spec: dict = field(default_factory=dict)
    wheelbase: float = 0.0         # a car's (IR-SIM's kinematics parameter; the CBF peer uses it)
    max_speed: float = 1.0         # IR-SIM's top speed of the robot (omni: the diagonal's)
    lidar_beams: int = 0           # the beams of the robot's lidar2d (0: it has none)
    occupancy: Optional[OccupancyMap] = None   # the world's obstacle_map (``_world_map``)
    footprint: Optional[Footprint] = None      # a rectangle robot's body (``_robot_footprint``)

    @property
    def dt(self) -> float:
        return self.system.dt

    @property
    def agent_radius(self) -> float:
        return self.radius

    @property
    def braking_distance(self) -> float:
        """How far the robot runs on while IR-SIM brakes it from its top speed under ``acce``:
        each step's velocity is the last one less a dt (IR-SIM clips a command to ``velocity
        +- acce * dt``), integrated over the step, so a component at speed v runs on
        dt sum_{i >= 1} max(0, v - i a dt); over the translational inputs (diff and acker: the
        speed; omni: both) the norm of the components'; v the larger of |vel_min|, |vel_max|;
        0 without acceleration limits."""
        idx = list(_TRANSLATIONAL[self.kinematics])
        v = np.maximum(np.abs(self.system.u_lower[idx]), np.abs(self.system.u_upper[idx]))
        a = self.acce[idx] if len(self.acce) > max(idx) else np.full(len(idx), np.inf)
        limited = np.isfinite(a) & (a > 0)
        dv = a[limited] * self.dt
        n = np.floor(v[limited] / dv)
        d = self.dt * (n * v[limited] - dv * n * (n + 1) / 2)
        return float(np.linalg.norm(d))

    def braking_workspace(self) -> Workspace:
        """The world box shrunk on every side by ``braking_distance`` (the box a kcpmpc MPC
        plans in: its model and plan may stop the robot at once, IR-SIM brakes it at ``acce``,
        so a plan that ends at the shrunk box's edge at top speed still stops inside the world's
        box), by less where the start or a target would otherwise lie within the robot's
        radius of the shrunk box (they keep that clearance, or the one they have)."""
        ws, d = self.workspace, self.braking_distance
        points = np.vstack([self.start[None, :2], self.targets])
        room = float(np.min(ws.signed_distance(points))) - self.radius
        d = min(d, max(room, 0.0), 0.45 * float(np.min(ws.upper - ws.lower)))
        return ws if d <= 0 else Workspace(ws.lower + d, ws.upper - d)

    @property
    def start_position(self) -> np.ndarray:
        return self.start[:2]

    @property
    def scenario(self) -> Scenario:
        """The world as a kcpmpc ``Scenario`` for the closed loop (run on an ``IRSimPlant``):
        its robot, start, targets, tolerance, radius, box and obstacles as measured at t = 0."""
        return Scenario(name=self.name, system=self.system, system_spec={"name": self.system.name},
                        start=self.start.copy(), targets=self.targets.copy(),
                        tolerance=self.tolerance, max_steps=self.max_steps,
                        agent_radius=self.radius, workspace=self.workspace,
                        obstacles=list(self.obstacles), source=str(self.path),
                        occupancy=self.occupancy, footprint=self.footprint)

    def check_lidar(self) -> None:
        """Refuse (one line) a world whose robot has no lidar2d of two or more beams, the
        sensor ``--obstacles lidar`` drives from."""
        if self.lidar_beams < 2:
            have = "none" if self.lidar_beams == 0 else f"one of {self.lidar_beams} beam"
            raise IRSimError(f"{self.path}: robot: --obstacles lidar needs a lidar2d sensor of 2 or "
                             f"more beams in the robot's sensors, the world has {have}")

    def robot_key(self) -> dict:
        """What a model learned for this world's robot depends on (the cache key's part): the
        robot block as written but for its start and goals (the data and the calibration worlds
        draw their own), the step time, the world box and the IR-SIM version."""
        robot = {k: v for k, v in self.robot_spec.items() if k not in ("state", "goal")}
        return {"robot": robot, "dt": self.dt, "workspace": self.workspace.to_dict(),
                "irsim": self.irsim_version}


WORLDS_DIR = names.WORLDS_DIR


def list_worlds() -> List[str]:
    """Names of the IR-SIM worlds shipped in kcpmpc/examples/irsim (without .yaml)."""
    return names.shipped_names(WORLDS_DIR, ".yaml")


def is_world(name: str) -> bool:
    """Whether a ``kcpmpc run`` argument names an IR-SIM world: a .yaml/.yml file or a shipped
    world's name."""
    return str(name).lower().endswith((".yaml", ".yml")) or str(name) in list_worlds()


def world_path(name: str) -> Path:
    """The file of an IR-SIM world: a path as given, or a shipped world by name."""
    path = Path(name)
    if not path.exists() and str(name) in list_worlds():
        path = WORLDS_DIR / f"{name}.yaml"
    return path


def _read_yaml(path: Path) -> dict:
    """A world file through the reader discipline (``kcpmpc.core.formats.read_world_document``),
    its failures as ``IRSimError``."""
    try:
        return read_world_document(path)
    except InputFileError as exc:
        raise IRSimError(str(exc)) from None


def _robot_block(spec: dict, path: Path) -> dict:
    robots = spec.get("robot")
    if isinstance(robots, dict):
        robots = [robots]
    if not isinstance(robots, list) or not robots or not isinstance(robots[0], dict):
        raise IRSimError(f"{path}: robot: kcpmpc needs one robot (a mapping under 'robot')")
    if len(robots) > 1 or robots[0].get("number", 1) != 1:
        raise IRSimError(f"{path}: robot: kcpmpc controls one robot, the world has more")
    return robots[0]


def make_env(path: Path, seed: Optional[int] = None):
    """An IR-SIM environment of a world file, headless; IR-SIM's own errors as one line.

    IR-SIM's ``EnvLogger`` removes its loguru sinks from a ``weakref.finalize`` of the
    environment, and a garbage collection inside loguru's ``logger.add`` (which the next
    environment's logger calls, holding loguru's lock) runs that finalizer there: a deadlock
    (loguru issue #712). So the previous environments' garbage is collected first and the
    collector is paused while the environment is built."""
    irsim = require_irsim()
    gc.collect()
    enabled = gc.isenabled()
    gc.disable()
    try:
        return irsim.make(str(path), display=False, headless=True, seed=seed, log_level="ERROR")
    except Exception as exc:  # IR-SIM validates the file; any failure is the file's
        raise IRSimError(f"{path}: IR-SIM cannot build the world: {type(exc).__name__}: {exc}") from None
    finally:
        if enabled:
            gc.enable()


def _robot_disc(robot) -> float:
    """Radius of the smallest disc about the robot's state point containing its shape."""
    verts = np.asarray(robot.original_vertices, dtype=float)  # (2, n), the shape at state 0
    return float(np.max(np.hypot(verts[0], verts[1])))


def _robot_footprint(robot) -> Optional[Footprint]:
    """A rectangle robot's ``Footprint`` (its shape at state 0 an axis-aligned rectangle centred
    on the heading's axis: IR-SIM's ``rectangle``, a car's about its rear axle) when it turns
    (``diff``, ``acker``: its state has a heading), else None."""
    verts = np.asarray(robot.original_vertices, dtype=float)
    if robot.kinematics not in ("diff", "acker") or verts.shape != (2, 4):
        return None
    lo, hi = verts.min(axis=1), verts.max(axis=1)
    on_box = np.all(np.isclose(verts, lo[:, None]) | np.isclose(verts, hi[:, None]), axis=0)
    if not on_box.all() or not math.isclose(lo[1], -hi[1], abs_tol=1e-9) or np.any(hi - lo <= 0):
        return None
    return Footprint(float(hi[0] - lo[0]), float(hi[1] - lo[1]), float((hi[0] + lo[0]) / 2))


def _kcpmpc_state(robot, system: IRSimSystem, heading: Optional[float] = None) -> np.ndarray:
    s = np.asarray(robot.state, dtype=float).ravel()
    v = np.asarray(robot.velocity, dtype=float).ravel()
    x = np.concatenate([s[:len(KINEMATICS[system.kinematics][0])], v[list(system.velocity_components)]])
    if heading is not None:  # unwrap: IR-SIM wraps the heading to (-pi, pi]
        x[2] = heading + math.remainder(x[2] - heading, 2.0 * math.pi)
    return x


def _measure(obj, as_disc: bool) -> Obstacle:
    """One IR-SIM obstacle as a kcpmpc obstacle at its pose now, with its current velocity."""
    import shapely
    velocity = [0.0, 0.0] if obj.static else np.asarray(obj.velocity_xy, float).ravel()[:2]
    geometry = obj.geometry
    if as_disc:
        c = shapely.minimum_bounding_circle(geometry)
        centre = np.asarray(c.centroid.coords[0])
        return Circle(centre, shapely.minimum_bounding_radius(geometry) + 1e-9, velocity=velocity)
    if obj.shape == "circle":
        centre = np.asarray(geometry.centroid.coords[0])
        return Circle(centre, float(obj.radius), velocity=velocity)
    if obj.shape == "linestring":  # IR-SIM's wall: the polyline itself collides (no thickness)
        return Wall(np.asarray(geometry.coords, dtype=float)[:, :2], 0.0, velocity=velocity)
    hull = np.asarray(geometry.convex_hull.exterior.coords)[:-1]
    return Polygon(hull, velocity=velocity)


def _obstacle_objects(env, path: Path) -> list:
    """The obstacles that can collide, with whether the controller sees each as a disc."""
    out = []
    for i, obj in enumerate(env.obstacle_list):
        if obj.unobstructed or obj.shape == "map":   # the world's grid: ``_world_map``
            continue
        if obj.shape not in ("circle", "rectangle", "polygon", "linestring"):
            raise IRSimError(f"{path}: obstacle {i} ({obj.name}): shape {obj.shape!r} is not "
                             f"supported; kcpmpc reads circle, rectangle, polygon and linestring")
        out.append((obj, (not obj.static) and obj.kinematics in _TURNING))
    return out


def _world_map(world, path: Path) -> Optional[OccupancyMap]:
    """The world's ``obstacle_map`` (an image or a generator such as ``perlin``, as IR-SIM
    built it: ``world.grid_map`` (nx, ny) of 0-100 along x then y, cells above 50 occupied,
    IR-SIM's own rule) as an ``OccupancyMap`` over the world box; None without one."""
    grid = getattr(world, "grid_map", None)
    if grid is None:
        return None
    grid = np.asarray(grid, dtype=float)
    if grid.ndim != 2 or grid.size > MAX_MAP_CELLS:
        raise IRSimError(f"{path}: world.obstacle_map: a grid of shape {grid.shape}, kcpmpc reads 2-D "
                         f"grids of at most {MAX_MAP_CELLS} cells")
    res_x, res_y = float(world.width) / grid.shape[0], float(world.height) / grid.shape[1]
    if not math.isclose(res_x, res_y, rel_tol=1e-6):
        raise IRSimError(f"{path}: world.obstacle_map: cells of {res_x:g} x {res_y:g} m; kcpmpc's maps "
                         f"have square cells (make the image's aspect the world's)")
    return OccupancyMap(np.where(grid > 50, 1, 0), res_x, np.asarray(world.offset, dtype=float))


def load_world(path, document: Optional[dict] = None) -> IRSimWorld:
    """Read an IR-SIM world file (as written for IR-SIM) into an ``IRSimWorld``; ``document``:
    the file's ``kcpmpc.core.formats.read_world_document``, if already read."""
    path = Path(path)
    spec = _read_yaml(path) if document is None else document
    robot_spec = _robot_block(spec, path)
    env = make_env(path, seed=0)
    irsim = require_irsim()
    robot = env.robot_list[0]
    kin = robot.kinematics
    if kin not in KINEMATICS:
        raise IRSimError(f"{path}: robot kinematics {kin!r} is not supported; kcpmpc controls "
                         f"{', '.join(KINEMATICS)}")
    if getattr(robot.kf, "mode", "steer") != "steer":
        raise IRSimError(f"{path}: robot: acker mode {robot.kf.mode!r}; kcpmpc drives mode 'steer'")
    # third-party private: IR-SIM has no public list of a robot's goals (``robot.goal`` is the
    # current one) nor of the world's box; tests/test_irsim.py::test_irsim_internals_kcpmpc_reads
    # fails when either changes
    queued = robot._goal  # third-party private (see above)
    goals = [] if queued is None else [np.asarray(g, float).ravel()[:2] for g in queued]
    if not goals or robot_spec.get("goal") is None:  # IR-SIM gives a robot without one a default
        raise IRSimError(f"{path}: robot: no goal; kcpmpc needs one or more goals as targets")
    world = env._world  # third-party private (see above)
    lower = np.asarray(world.offset, float)
    ws = Workspace(lower, lower + [float(world.width), float(world.height)])
    u_lower, u_upper = (np.asarray(v, float).ravel() for v in (robot.vel_min, robot.vel_max))
    if np.any(u_lower >= u_upper):
        raise IRSimError(f"{path}: robot: vel_min {u_lower.tolist()} must be below vel_max {u_upper.tolist()}")
    spec_hash = hashlib.sha256(json.dumps(robot_spec, sort_keys=True, default=str).encode()).hexdigest()[:16]
    acce = np.asarray(robot.info.acce, float).ravel()
    cls = irsim_system(kin, velocity_state=bool(np.any(np.isfinite(acce))))
    wheelbase = float(getattr(robot.kf, "wheelbase", 0.0) or 0.0)
    system = cls(float(env.step_time), u_lower, u_upper, ws.lower.tolist(), ws.upper.tolist(), spec_hash,
                 wheelbase, acce.tolist() if np.any(np.isfinite(acce)) else None)
    start = _kcpmpc_state(robot, system)
    obstacles = [_measure(o, disc) for o, disc in _obstacle_objects(env, path)]
    targets = np.array(goals)
    custom: dict = spec["custom"] if isinstance(spec.get("custom"), dict) else {}
    points = np.vstack([start[:2], targets])
    length = float(np.linalg.norm(np.diff(points, axis=0), axis=1).sum())
    speed = max(float(robot.max_speed), 1e-3)
    max_steps = custom.get("max_steps", math.ceil((length / (0.25 * speed) + 10.0 * len(points)) / system.dt))
    try:
        check_number("custom.max_steps", max_steps, integer=True, at_least=1)
    except ValueError as exc:
        raise IRSimError(f"{path}: {exc}") from None
    occupancy = _world_map(world, path)
    if occupancy is None and any(o.shape == "map" for o in env.obstacle_list):
        raise IRSimError(f"{path}: world.obstacle_map: IR-SIM {irsim.__version__} made a map obstacle "
                         f"but no grid_map kcpmpc can read")
    radius = _robot_disc(robot)
    footprint = _robot_footprint(robot)
    if occupancy is not None:
        world_block = spec.get("world")
        mode = str(world_block.get("collision_mode", "stop") if isinstance(world_block, dict) else "stop")
        _check_start_on_map(occupancy, start[:3], radius, path, mode, footprint)
        _check_goals_on_map(occupancy, targets, radius, float(robot.goal_threshold), path, footprint)
    return IRSimWorld(name=path.stem, path=path, spec=spec, kinematics=kin, system=system,
                      start=start, targets=targets, tolerance=float(robot.goal_threshold),
                      radius=radius, acce=acce,
                      workspace=ws, obstacles=obstacles, max_steps=int(max_steps),
                      irsim_version=irsim.__version__, robot_spec=robot_spec,
                      wheelbase=wheelbase,
                      max_speed=speed, lidar_beams=_lidar_beams(robot), occupancy=occupancy,
                      footprint=footprint)


def _check_start_on_map(occupancy: OccupancyMap, pose: np.ndarray, radius: float, path: Path,
                        collision_mode: str, footprint: Optional[Footprint] = None) -> None:
    """The robot's start on the map, before any work. IR-SIM checks collisions at ``reset``: in
    ``collision_mode`` 'stop' a robot whose disc touches the map there is stopped for good, so
    any contact (overlap >= 0) is refused in one line. In the other modes IR-SIM lets it move: an
    overlap of at most half a cell (the map's own quantisation) is accepted with a warning (the
    reference leads out of the inflated obstacles first), a deeper one refused. A ``footprint``'s
    covering discs are checked at the start pose instead of the bounding disc."""
    position = pose[:2]
    if footprint is not None:
        radius = footprint.disc_radius
        overlap = radius - float(occupancy.signed_distance(footprint.centres(pose[:3])).min())
    else:
        overlap = radius - float(occupancy.signed_distance(position[None])[0])
    tolerance = -_TOUCH if collision_mode == "stop" else START_OVERLAP_CELLS * occupancy.resolution
    if overlap > tolerance:
        allowed = ("IR-SIM's collision_mode 'stop' stops a robot touching the map at reset" if collision_mode == "stop"
                   else f"at most {tolerance:.4g} m, half a cell, is accepted")
        raise IRSimError(f"{path}: robot: the start {position.tolist()} touches the obstacle_map's "
                         f"occupied cells (overlap {max(overlap, 0.0):.4g} m, robot disc radius {radius:.4g} m; "
                         f"{allowed})")
    if overlap >= -_TOUCH:
        log.warning("%s: robot: the start %s touches the obstacle_map's occupied cells (overlap %.3g m, "
                    "within half a cell); leading out first", path.name, position.tolist(), max(overlap, 0.0))


def _check_goals_on_map(occupancy: OccupancyMap, goals: np.ndarray, radius: float, threshold: float,
                        path: Path, footprint: Optional[Footprint] = None) -> None:
    """Each goal must have a point within IR-SIM's ``goal_threshold`` where the robot's disc is
    clear of the map's occupied cells (sampled on rings round the goal, exact distances), else
    it cannot be reached without a collision: refused in one line before any work. A
    ``footprint``'s covering discs are checked at 36 headings at every tenth point instead."""
    angles = np.linspace(0.0, 2.0 * np.pi, 360, endpoint=False)
    rings = np.linspace(0.0, threshold, 11)[:, None, None] * np.stack([np.cos(angles), np.sin(angles)], -1)
    for k, goal in enumerate(goals):
        points = (goal + rings).reshape(-1, 2)
        if footprint is not None:
            radius = footprint.disc_radius
            headings = np.linspace(0.0, 2.0 * np.pi, 36, endpoint=False)
            poses = np.concatenate([np.repeat(points[::10], len(headings), axis=0),
                                    np.tile(headings, len(points[::10]))[:, None]], axis=1)
            centres = footprint.centres(poses)
            best = float(occupancy.signed_distance(centres.reshape(-1, 2)).reshape(len(poses), -1)
                         .min(axis=1).max()) - radius
        else:
            best = float(occupancy.signed_distance(points).max()) - radius
        if best <= 0.0:
            raise IRSimError(f"{path}: robot: goal {k} {goal.tolist()} cannot be reached clear of the "
                             f"obstacle_map: within its goal_threshold {threshold:g} m the robot disc "
                             f"(radius {radius:.4g} m) comes at best {best:.3g} m from occupied cells")


def _lidar_beams(robot) -> int:
    """The beams of the robot's lidar2d (IR-SIM's ``robot.lidar``), 0 without one."""
    lidar = getattr(robot, "lidar", None)
    return 0 if lidar is None else int(lidar.number)


_TMP: Optional[tempfile.TemporaryDirectory] = None


def _write_yaml(spec: dict, name: str) -> Path:
    """A world spec as a YAML file in this process's scratch directory (IR-SIM reads files)."""
    import yaml
    global _TMP
    if _TMP is None:
        _TMP = tempfile.TemporaryDirectory(prefix="kcpmpc-irsim-")
    path = Path(_TMP.name) / f"{name}.yaml"
    path.write_text(yaml.safe_dump(spec, sort_keys=False), encoding="utf-8")
    return path


def world_from_dict(spec: dict, name: str) -> IRSimWorld:
    """An ``IRSimWorld`` from a world spec (the YAML's mapping), e.g. a random one."""
    return load_world(_write_yaml(spec, name))


def variant(world: IRSimWorld, name: str, robot: Optional[dict] = None, obstacles: bool = True,
            world_keys: Optional[dict] = None) -> Path:
    """A copy of a world's file with the robot block updated by ``robot`` (e.g. a behaviour),
    without obstacles if ``obstacles`` is False, and with ``world_keys`` set."""
    spec = copy.deepcopy(world.spec)
    block = copy.deepcopy(world.robot_spec)
    block.update(robot or {})
    block = {k: v for k, v in block.items() if v is not None}
    spec["robot"] = [block]
    if not obstacles:
        spec.pop("obstacle", None)
    spec["world"] = {**(spec.get("world") or {}), **(world_keys or {})}
    return _write_yaml(spec, name)


# -- the plant -----------------------------------------------------------------------------------------
class IRSimPlant:
    """An IR-SIM world as a ``kcpmpc.core.protocols.Plant``: ``apply(u)`` is one ``env.step``.

    ``path`` is the file IR-SIM runs (by default the world's own; ``variant`` makes others, e.g.
    with an IR-SIM behaviour driving the robot: then ``apply(None)`` lets it drive). The state is
    IR-SIM's robot state with the heading unwrapped; ``obstacles()`` are measured now (the
    controller's view, see the module docstring); ``clearance()`` is the exact clearance of the
    robot disc to every obstacle's current shape, ``collided()`` IR-SIM's collision flag.
    ``judged`` holds (obstacle clearance, box clearance, IR-SIM collision flag) after the reset
    and after every step: IR-SIM's judgement of the run, whoever drives it; ``track`` the exact
    obstacles' centres at the same times (for figures).
    """

    def __init__(self, world: IRSimWorld, path: Optional[Path] = None):
        self.world = world
        self.path = Path(path) if path is not None else world.path
        self.dt = world.dt
        self.t = 0.0
        self.env: Any = None   # the IR-SIM environment, made on the first reset
        self._seed: Optional[int] = None
        self._heading: Optional[float] = None

    def reset(self, x0: Optional[np.ndarray] = None, seed: Optional[int] = None) -> np.ndarray:
        if self.env is None or seed != self._seed:
            self.env = make_env(self.path, seed=seed)
            self._seed = seed
            self._objects = _obstacle_objects(self.env, self.path)
        else:
            self.env.reset()
        self.robot = self.env.robot_list[0]
        if x0 is not None:
            x0 = np.asarray(x0, dtype=float)
            n = len(KINEMATICS[self.world.kinematics][0])
            state = np.asarray(self.robot.state, float).ravel().copy()
            state[:n] = x0[:n]
            self.robot.set_state(state.reshape(-1, 1))
            velocity = np.zeros(self.world.system.n_u)
            velocity[list(self.world.system.velocity_components)] = x0[n:]
            self.robot.set_velocity(velocity.reshape(-1, 1))
            self.env.refresh()
        self.t = 0.0
        self._heading = None
        self.track: List[List[np.ndarray]] = []
        self.judged = [self._judge()]
        return self.state()

    def _judge(self) -> Tuple[float, float, bool]:
        exact = self.exact_obstacles()
        self.track.append([ob.center_at(0.0) for ob in exact])
        return (*self.clearance(exact), self.collided())

    def state(self) -> np.ndarray:
        x = _kcpmpc_state(self.robot, self.world.system, self._heading)
        self._heading = float(x[2])
        return x

    def apply(self, u: Optional[np.ndarray]) -> np.ndarray:
        if u is None:
            self.env.step()
        else:
            self.env.step(np.asarray(u, dtype=float).reshape(-1, 1))
        self.t += self.dt
        self.judged.append(self._judge())
        return self.state()

    def obstacles(self) -> List[Obstacle]:
        return [_measure(obj, disc) for obj, disc in self._objects]

    def exact_obstacles(self) -> List[Obstacle]:
        """Every obstacle that can collide at its exact current shape (the judge's view)."""
        return [_measure(obj, False) for obj, _ in self._objects]

    def clearance(self, exact: Optional[List[Obstacle]] = None) -> Tuple[float, float]:
        """(obstacle, world-box) clearance of the robot disc now; +inf without obstacles. A robot
        with a ``footprint``: of its rectangle (shapely's distance to the obstacles' outlines;
        where it touches one, its covering discs' signed distance, <= 0; to the box, its
        corners')."""
        pose = np.asarray(self.robot.state, dtype=float).ravel()[:3]
        obs = self.exact_obstacles() if exact is None else exact
        fp, ws = self.world.footprint, self.world.workspace
        if fp is None:
            r = self.world.radius
            d = float(min_signed_distance(obs, pose[:2], 0.0, r)) if obs else math.inf
            return d, float(ws.signed_distance(pose[:2], r))
        import shapely
        corners = fp.outline(pose)
        d = math.inf
        if obs:
            outlines = [shapely.Polygon(ring) for ob in obs for ring in ob.outline(0.0)]
            d = float(np.min(shapely.distance(shapely.Polygon(corners), outlines)))
            if d <= 0.0:
                d = min(0.0, min(float(min_signed_distance(obs, c, 0.0, fp.disc_radius))
                                 for c in fp.centres(pose)))
        return d, float(np.min(ws.signed_distance(corners, 0.0)))

    def collided(self) -> bool:
        return bool(self.robot.collision)

    def scan(self) -> LaserScan:
        """The robot's lidar2d scan now (IR-SIM's ``get_lidar_scan``, ROS fields) as a
        ``LaserScan`` at the sensor's pose; a beam that hit nothing reads ``range_max``, which
        the scan counts as no return. The noise is IR-SIM's ``std`` when its ``noise`` is on."""
        self.world.check_lidar()
        lidar = self.robot.lidar
        d = self.robot.get_lidar_scan()
        pose = np.asarray(lidar.lidar_origin, dtype=float).ravel()[:3]
        return LaserScan(float(d["angle_min"]), float(d["angle_increment"]), np.asarray(d["ranges"], float),
                         float(d["range_min"]), float(d["range_max"]), pose, t=self.t,
                         noise_std=float(lidar.std) if lidar.noise else 0.0)

    def arrived(self) -> bool:
        """IR-SIM's own arrival flag (its last goal reached)."""
        return bool(self.robot.arrive)


# -- data recorded in IR-SIM ----------------------------------------------------------------------
def record_data(world: IRSimWorld, n_episodes: int = 100, steps: int = 50, seed: int = 0,
                hold: Tuple[int, int] = (1, 5)) -> Trajectories:
    """Random excitation of the world's robot in IR-SIM (Algorithm 1, line 1, without equations).

    The robot alone (no obstacles, collisions off) starts each episode at a state uniform in the
    world box (heading uniform, steering and a velocity in the state uniform in their bounds), and is driven by commands uniform in [vel_min, vel_max], each held for a random number
    of steps in ``hold`` (``kcpmpc.models.data.RandomInputs`` through the closed loop); IR-SIM applies its
    acceleration limits. Recorded: the measured states (heading unwrapped) and the commanded inputs.
    """
    if n_episodes < 1 or steps < 1:
        raise ValueError(f"n_episodes and steps must be >= 1, got {n_episodes} and {steps}")
    path = variant(world, f"{world.name}-record", robot={"behavior": None, "sensors": None},
                   obstacles=False, world_keys={"collision_mode": "unobstructed"})
    plant = IRSimPlant(world, path)
    system = world.system
    rng = np.random.default_rng(seed)
    lo, hi = np.asarray(system.sample_lower), np.asarray(system.sample_upper)
    controller = RandomInputs(system, rng, hold)
    data = Trajectories()
    plant.reset(seed=seed)
    for _ in range(n_episodes):
        data.append(*record_episode(controller, plant, system, rng.uniform(lo, hi), steps, seed))
    return data


class _Replayed:
    """Mixin: an obstacle whose displacement follows a recorded track (for figures only)."""

    def replay(self, times: np.ndarray, offsets: np.ndarray):
        """Follow the recorded track: displacement ``offsets`` (K, 2) at ``times`` (K,)."""
        self._times, self._offsets = times, offsets
        return self

    @property
    def moving(self) -> bool:
        return bool(np.ptp(self._offsets, axis=0).max() > 0) if len(self._offsets) else False

    def displacement(self, t) -> np.ndarray:
        t = np.asarray(t, dtype=float)
        out = np.stack([np.interp(t, self._times, self._offsets[:, i]) for i in range(2)], axis=-1)
        return out


_REPLAYED: Dict[type, type] = {}


def _replayed_kind(kind: type) -> Any:
    """The kind with the ``_Replayed`` motion (one class per kind)."""
    if kind not in _REPLAYED:
        _REPLAYED[kind] = type(f"Replayed{kind.__name__}", (_Replayed, kind), {})
    return _REPLAYED[kind]


def replayed_obstacles(plant: IRSimPlant) -> List[Obstacle]:
    """The obstacles of the plant's last run, each moving along its recorded track (its shape
    at t = 0 translated): what ``kcpmpc.app.plotting`` draws for an IR-SIM run."""
    times = plant.dt * np.arange(len(plant.track))
    out = []
    shapes = plant.exact_obstacles()
    for j, ob in enumerate(shapes):
        centres = np.array([row[j] for row in plant.track]).reshape(-1, 2)
        offsets = centres - centres[0] if len(centres) else np.zeros((0, 2))
        start = ob.translated(centres[0] - ob.center_at(0.0)) if len(centres) else ob
        base: Any = _replayed_kind(type(ob)).from_dict(start.to_dict())
        out.append(base.replay(times, offsets))
    return out


# -- random worlds -------------------------------------------------------------------------------
def _convex_ring(rng, size: float) -> list:
    k = int(rng.integers(3, 7))
    angles = 2 * np.pi * (np.arange(k) + rng.uniform(-0.3, 0.3, k)) / k
    ring = size * np.stack([np.cos(angles), np.sin(angles)], axis=1) * [1.0, rng.uniform(0.5, 1.0)]
    return ring.round(4).tolist()


def _segment_distance(p, a, b) -> float:
    ab = b - a
    s = float(np.clip((p - a) @ ab / max(ab @ ab, 1e-12), 0.0, 1.0))
    return float(np.linalg.norm(p - (a + s * ab)))


def random_world_spec(rng, robot: dict, world: Optional[dict] = None, n_obstacles=(4, 7),
                      moving: float = 0.4, radius: float = 0.3) -> dict:
    """A random IR-SIM world (a YAML mapping) for ``robot`` (its block as in a world file: the
    state and goal are drawn here) in the box of ``world`` (default 8 m x 8 m, dt 0.1 s).

    Start and goal on opposite sides of the box (>= 60% of its size apart), then obstacles by
    rejection: circles, rotated rectangles and convex polygons, a fraction ``moving`` of them
    moving (omni, IR-SIM's ``dash`` behaviour toward a goal of their own, 0.15-0.4 m/s). Every
    obstacle keeps 0.5 m plus the robot's ``radius`` from the start and the goal, over its whole
    straight path for a moving one, and from the other obstacles. Deterministic in ``rng``.
    """
    rng = np.random.default_rng(rng)
    w = {"height": 8, "width": 8, "step_time": 0.1, "offset": [0, 0], "collision_mode": "stop",
         **(world or {})}
    lo = np.asarray(w.get("offset", [0, 0]), float)
    size = np.array([float(w["width"]), float(w["height"])])
    hi = lo + size
    centre = lo + size / 2
    a = rng.uniform(-np.pi, np.pi)
    direction = np.array([np.cos(a), np.sin(a)])
    half = 0.38 * size * np.abs(direction) + 0.0
    start = np.clip(centre - half * np.sign(direction) + rng.uniform(-0.3, 0.3, 2), lo + 0.6, hi - 0.6)
    goal = np.clip(centre + half * np.sign(direction) + rng.uniform(-0.3, 0.3, 2), lo + 0.6, hi - 0.6)
    heading = math.atan2(*(goal - start)[::-1]) + rng.uniform(-np.pi / 2, np.pi / 2)
    block = copy.deepcopy(robot)
    state = [float(start[0]), float(start[1]), float(heading)]
    kin = (block.get("kinematics") or {}).get("name", "diff")
    if kin == "acker":
        state.append(0.0)
    block.update({"state": state, "goal": [float(goal[0]), float(goal[1]), 0.0]})
    block.pop("distribution", None)
    obstacles: List[dict] = []
    placed: List[Tuple[np.ndarray, float]] = []
    lo_n, hi_n = (int(v) for v in ((n_obstacles, n_obstacles) if isinstance(n_obstacles, int) else n_obstacles))
    for _ in range(int(rng.integers(lo_n, hi_n + 1))):
        for _try in range(200):
            c = rng.uniform(lo + 0.5, hi - 0.5)
            kind = rng.choice(["circle", "rectangle", "polygon"], p=[0.4, 0.3, 0.3])
            shape: Dict[str, Any]
            if kind == "circle":
                radius_o = round(float(rng.uniform(0.2, 0.5)), 3)
                shape, bound = {"name": "circle", "radius": radius_o}, radius_o
            elif kind == "rectangle":
                length, width = (round(float(rng.uniform(*r)), 3) for r in ((0.4, 1.2), (0.2, 0.5)))
                shape = {"name": "rectangle", "length": length, "width": width}
                bound = 0.5 * math.hypot(length, width)
            else:
                ring = _convex_ring(rng, float(rng.uniform(0.25, 0.5)))
                shape = {"name": "polygon", "vertices": ring}
                bound = float(np.max(np.linalg.norm(ring, axis=1)))
            ob: Dict[str, Any] = {"shape": shape, "state": [round(float(c[0]), 3), round(float(c[1]), 3),
                                            round(float(rng.uniform(0, np.pi)), 3)]}
            path_end = c
            if rng.random() < moving:
                g = rng.uniform(lo + 0.5, hi - 0.5)
                speed = round(float(rng.uniform(0.15, 0.4)), 3)
                ob.update({"kinematics": {"name": "omni"}, "behavior": {"name": "dash"},
                           "goal": [round(float(g[0]), 3), round(float(g[1]), 3), 0.0],
                           "vel_min": [-speed, -speed], "vel_max": [speed, speed]})
                path_end = g
            keep = bound + radius + 0.5
            if (_segment_distance(start, c, path_end) < keep + 0.3
                    or _segment_distance(goal, c, path_end) < keep):
                continue
            if any(np.linalg.norm(c - q) < bound + r + 0.1 for q, r in placed):
                continue
            obstacles.append(ob)
            placed.append((c, bound))
            break
    return {"world": w, "robot": [block], "obstacle": obstacles}
