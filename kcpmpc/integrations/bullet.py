"""PyBullet's robots as an external plant (``pip install 'kcpmpc[pybullet]'``).

PyBullet (https://pybullet.org, zlib licence) simulates rigid bodies with contacts and friction;
``pybullet_data`` ships two real robots kcpmpc drives here, each on a plane, headless
(``p.DIRECT``, one physics client per plant, so plants in one process never share a world):

* ``husky``: Clearpath's Husky (``husky/husky.urdf``), four driven wheels, skid steering. Its
  URDF gives the wheels' radius (0.17775 m) and no motor limits; the top speed is Clearpath's
  1.0 m/s and the wheel torque limit ``HUSKY_TORQUE`` (at full size; torque scales with the
  robot's size). Inputs: the commanded rim speeds of the left and right wheel pairs [m/s].
* ``racecar``: the MIT racecar (``racecar/racecar.urdf``), rear-wheel drive with Ackermann
  steering hinges. Its URDF gives the wheel radius (0.05 m), the wheels' effort limit (10 N m)
  and speed limit (100 rad/s), and the steering range (+-1 rad). Inputs: the commanded rim
  speed of the wheels [m/s] (within the URDF's speed limit and the top speed ``max_speed``)
  and the commanded steering angle [rad].

A wheel's input is its rim speed, the commanded angular speed times the wheel's radius, so the
inputs are metres per second at any scale.

Each robot is loaded at ``scale`` (``loadURDF``'s ``globalScaling``: the geometry scaled, the
masses as written), so the robot fits the scenario it drives in; its wheel radius, wheelbase and
footprint scale with it. Every control period the plant commands the wheel (and steering)
joint motors (``VELOCITY_CONTROL`` of the wheels and ``POSITION_CONTROL`` of the hinges, each
with its torque limit) and steps the physics at ``PHYSICS_HZ`` for the period. The measured state
is the base link's pose and planar velocities in the body frame: (x, y, yaw, forward speed,
lateral speed, yaw rate), the racecar's also with its measured steering angle (the hinges'
mean); the robot has inertia, slips when it turns (the Husky skids) and its motors saturate,
so a model needs the velocities.

Scenario obstacles become bodies: every convex piece of an obstacle's ``outline`` (a circle's
96-gon, a polygon, each segment of a wall) is the convex hull of that ring extruded to
``OBSTACLE_HEIGHT``, static, or for a moving obstacle moved kinematically along its motion model
at every physics step. A step collides when PyBullet reports a contact between the robot and
an obstacle at any physics step of the period (a point of its contact manifold at a distance of
at most 0 or with a normal force; the manifold also holds near misses a few millimetres apart); the clearance is PyBullet's closest distance
(``getClosestPoints``) between the robot's collision geometry and the obstacles, the box
clearance that of the robot's bounding disc to the workspace (a car's: that of its body's
rectangle, ``BulletPlant.body_footprint``, at its pose). ``scan()`` is a planar lidar
from ``rayTestBatch`` (the robot's own bodies are not hit) as a ``LaserScan``.

The equations of the robots are never used: kcpmpc learns their models from data recorded by
driving them with random inputs (``record_bullet_data``).
"""
from __future__ import annotations

import contextlib
import functools
import math
import os
import sys
from dataclasses import dataclass
from typing import Any, Dict, List, Optional, Sequence, Tuple

import numpy as np
from numpy.typing import ArrayLike
from tqdm.auto import tqdm

from ..core import LaserScan, check_number
from ..models import (Custom, Dictionary, Inputs, Polynomial, Product, RandomInputs, Trajectories,
                      record_episode, register_feature, register_input_dictionary)
from ..world import (Footprint, Obstacle, Scenario, System, Workspace, register_system, snapshot, steering_radius,
                     system_names, unregister_system)

__all__ = ["BulletError", "require_pybullet", "ROBOTS", "PLANT_NAMES", "RobotSpec", "BulletSystem",
           "BulletHusky", "BulletRacecar", "bullet_system", "measured_turning_radius", "parse_plant", "BulletPlant",
           "record_bullet_data", "registered_systems", "PHYSICS_HZ", "OBSTACLE_HEIGHT", "HUSKY_TORQUE",
           "GROUND_PERIOD", "skid_inputs", "ExcitationInputs", "AT_BOUNDS",
           "EXCITATION_HOLD"]

MISSING = "PyBullet is not installed; install the extra: pip install 'kcpmpc[pybullet]'"
#: PyBullet's default physics rate [Hz]
PHYSICS_HZ = 240
#: height of the obstacles' bodies [m] (above any robot and its lidar)
OBSTACLE_HEIGHT = 1.0
#: the Husky's wheel torque limit at full size [N m] (its URDF gives none): enough to skid-turn
#: the 46 kg robot on the plane's friction and to reach 1 m/s within about half a second
HUSKY_TORQUE = 40.0
#: the probability that a recorded input component is at one of its bounds (``ExcitationInputs``)
AT_BOUNDS = 0.3
#: the range of steps a recorded command is held for (``ExcitationInputs``)
EXCITATION_HOLD = (1, 8)
#: the lidar's height above the base link's origin, as a fraction of the robot's height
_LIDAR_AT = 0.5
#: collision filter group of the robot's links: the lidar's rays (mask ``_SEEN``) do not hit them
_ROBOT_GROUP, _SEEN = 2, 1


class BulletError(ValueError):
    """PyBullet missing or a plant kcpmpc does not have: one line naming the problem."""


def require_pybullet():
    """The ``pybullet`` and ``pybullet_data`` modules, or ``BulletError`` naming the extra. The
    import is quiet: PyBullet's C module prints its build time on the process's stdout, which
    would corrupt a command's output there (``_quiet``)."""
    try:
        with _quiet():
            import pybullet
        import pybullet_data
    except ImportError:
        raise BulletError(MISSING) from None
    return pybullet, pybullet_data


@contextlib.contextmanager
def _quiet():
    """Silence PyBullet's C-level prints (the URDF importer's warnings about links without
    inertia go to the process's stdout, not through Python)."""
    sys.stdout.flush()
    sys.stderr.flush()
    saved = [os.dup(1), os.dup(2)]
    with open(os.devnull, "wb") as null:
        try:
            os.dup2(null.fileno(), 1)
            os.dup2(null.fileno(), 2)
            yield
        finally:
            os.dup2(saved[0], 1)
            os.dup2(saved[1], 2)
            for fd in saved:
                os.close(fd)


@dataclass(frozen=True)
class RobotSpec:
    """One robot of ``pybullet_data`` at full size: its URDF, the joints that drive and steer it,
    the wheel radius [m], the wheel torque limit [N m], the wheel speed limit [rad/s] (inf: the
    URDF has none), the top speed [m/s] the inputs are bounded by, the steering range [rad],
    and the scale it is loaded at by default."""

    urdf: str
    left: Tuple[str, ...]
    right: Tuple[str, ...]
    steering: Tuple[str, ...]
    wheel_radius: float
    torque: float
    wheel_speed_limit: float
    max_speed: float
    max_steer: float
    scale: float
    wheelbase: float = 0.0
    driven: Tuple[str, ...] = ()


ROBOTS: Dict[str, RobotSpec] = {
    "husky": RobotSpec("husky/husky.urdf", ("front_left_wheel", "rear_left_wheel"),
                       ("front_right_wheel", "rear_right_wheel"), (), 0.17775, HUSKY_TORQUE, math.inf,
                       1.0, 0.0, 0.3),
    "racecar": RobotSpec("racecar/racecar.urdf", ("left_rear_wheel_joint", "left_front_wheel_joint"),
                         ("right_rear_wheel_joint", "right_front_wheel_joint"),
                         ("left_steering_hinge_joint", "right_steering_hinge_joint"), 0.05, 10.0, 100.0,
                         1.0, 1.0, 0.6, wheelbase=0.325,
                         driven=("left_rear_wheel_joint", "right_rear_wheel_joint")),
}
PLANT_NAMES = tuple(f"pybullet:{name}" for name in ROBOTS)


def parse_plant(name: str) -> str:
    """The robot of a plant name ``pybullet:ROBOT``; an unknown one is one line listing them."""
    prefix, _, robot = str(name).partition(":")
    if prefix != "pybullet" or robot not in ROBOTS:
        raise BulletError(f"--plant: unknown plant {name!r}; known: {', '.join(PLANT_NAMES)}")
    return robot


# -- the robots as kcpmpc Systems whose equations are unknown ---------------------------------------
class BulletSystem(System):
    """A PyBullet robot seen from kcpmpc: state layout, input bounds (the top speed as a rim
    speed, the steering range), which components are the position and the heading, the control
    period. The dynamics are PyBullet's and unknown here (neither ``step`` nor ``dynamics``):
    the model is learned from recorded data and the closed loop runs on ``BulletPlant``.
    ``scale`` is the robot's size relative to its URDF."""

    robot = "husky"
    position_indices = (0, 1)
    angle_indices = (2,)
    heading_index = 2

    def __init__(self, dt: float = 0.1, u_lower: Optional[Sequence[float]] = None,
                 u_upper: Optional[Sequence[float]] = None, scale: Optional[float] = None):
        spec = ROBOTS[self.robot]
        self.scale = check_number("scale", spec.scale if scale is None else scale, greater_than=0)
        top = min(spec.max_speed, spec.wheel_speed_limit * self.wheel_radius)
        lower, upper = [-top], [top]
        if spec.steering:
            lower.append(-spec.max_steer)
            upper.append(spec.max_steer)
        else:
            lower, upper = lower * 2, upper * 2
        super().__init__(dt, lower if u_lower is None else u_lower, upper if u_upper is None else u_upper)
        n = len(self.state_names)
        # recordings start at rest anywhere in the default box, any heading
        self.sample_lower = (-3.0, -3.0, -math.pi) + (0.0,) * (n - 3)
        self.sample_upper = (3.0, 3.0, math.pi) + (0.0,) * (n - 3)

    @property
    def spec(self) -> RobotSpec:
        return ROBOTS[self.robot]

    @property
    def wheel_radius(self) -> float:
        """The wheels' radius at this scale [m]."""
        return self.spec.wheel_radius * self.scale

    @property
    def wheelbase(self) -> float:
        """Front to rear axle at this scale [m] (the racecar's; 0 for the Husky)."""
        return self.spec.wheelbase * self.scale

    @property
    def lift_dim(self) -> int:
        """The default lift dimension: the state part of the lift (the state, cos/sin of the
        heading and their products with the velocities: 17 for the Husky, 25 for the racecar)
        and a few free features."""
        return 20 if self.n_x == 6 else 30

    @property
    def speed_range(self) -> Optional[Tuple[float, float]]:
        """The car's signed speed bounds [m/s] (its rim speed bounds)."""
        if not self.spec.steering:
            return None
        return float(self.u_lower[0]), float(self.u_upper[0])

    @property
    def turning_radius(self) -> float:
        """The car's tightest turn as PyBullet drives it (``measured_turning_radius``); 0 for the
        Husky. The kinematic wheelbase / tan(steering bound) (``steering_radius``) is only a lower
        bound: the hinges turn in parallel (the URDF has no Ackermann linkage) and the tyres slip
        at speed, so a reference planned with it asks for turns the car cannot drive."""
        if not self.spec.steering:
            return 0.0
        kinematic = steering_radius(self.wheelbase, min(-float(self.u_lower[1]), float(self.u_upper[1])))
        return max(kinematic, measured_turning_radius(self.robot, float(self.scale), float(self.dt),
                                                      tuple(self.u_lower), tuple(self.u_upper)))


class BulletHusky(BulletSystem):
    """The Husky on PyBullet: inputs the left and right wheels' rim speeds [m/s]."""

    name = "pybullet-husky"
    robot = "husky"
    state_names = ("x", "y", "theta", "v_forward", "v_lateral", "yaw_rate")
    input_names = ("wheel_left", "wheel_right")
    default_u_lower = (-1.0, -1.0)
    default_u_upper = (1.0, 1.0)


class BulletRacecar(BulletSystem):
    """The racecar on PyBullet: inputs the wheels' rim speed [m/s] and the steering angle
    [rad]; the measured steering angle is a state (the hinges follow their command at a bounded
    torque)."""

    name = "pybullet-racecar"
    robot = "racecar"
    state_names = ("x", "y", "theta", "v_forward", "v_lateral", "yaw_rate", "steer_angle")
    input_names = ("wheel_speed", "steer")
    default_u_lower = (-1.0, -1.0)
    default_u_upper = (1.0, 1.0)


_SYSTEMS = {"husky": BulletHusky, "racecar": BulletRacecar}

#: the period in the heading [rad] of the friction of PyBullet's ground: Bullet takes a contact's
#: two friction directions from its normal alone (``btPlaneSpace1``), so on a level plane they are
#: the world's x and y axes whatever the robot's heading, and a robot whose wheels slide sideways
#: (the Husky's skid turn) feels a friction that repeats every quarter turn of its heading
GROUND_PERIOD = math.pi / 2


@register_feature("pybullet-ground")
def _ground_harmonics(x, u, m) -> list:
    """cos and sin of the heading's harmonic of ``GROUND_PERIOD`` (``Custom("pybullet-ground")``)."""
    k = 2.0 * math.pi / GROUND_PERIOD
    return [m.cos(k * x[BulletSystem.heading_index]), m.sin(k * x[BulletSystem.heading_index])]


def skid_inputs() -> tuple:
    """A lifted input for the skid-steered Husky (``register_input_dictionary(BulletHusky,
    skid_inputs)`` makes it the ``bilinear`` and MLP lifts' input; by default the Husky has the raw
    rim speeds): w = [the monomials of the rim speeds up to degree 3, cos and sin of the heading's
    harmonic of ``GROUND_PERIOD``, their products with the rim speeds], at degree 1.

    In a skid turn the wheels slide sideways and the yaw rate is set by friction, not by the
    wheels' speeds: under a constant command it swings with the heading's quarter turn (the same
    from start headings a quarter turn apart; the swing stays at finer physics steps and with more
    solver iterations), the ground's friction directions being the world's axes (``GROUND_PERIOD``). The heading is
    measured, so this is part of the state's dynamics; its harmonic is evaluated at the predicted
    heading at every step of a rollout. The squares and cubes carry the slip's nonlinear
    response to the rim speeds. The Husky's default (registered below); its model needs data
    at the input bounds, where the MPC drives (``ExcitationInputs``): the cubic monomials
    extrapolate badly to corners of the input box that uniform excitation rarely visits."""
    ground = Custom("pybullet-ground")
    return Dictionary([Polynomial(inputs=(0, 1), degree=3), ground, Product([ground, Inputs()])], inputs=True), 1


register_input_dictionary(BulletHusky, skid_inputs)


@contextlib.contextmanager
def registered_systems():
    """The robots' systems registered by name (``kcpmpc.world.systems.register_system``) while
    scenarios of them are parsed or drawn (the scenario format and ``random_scenario`` look
    systems up by name), and forgotten afterwards: they have no equations, so they are no
    systems of ``--system`` or of a scenario file."""
    added = [cls for cls in _SYSTEMS.values() if cls.name not in system_names()]
    for cls in added:
        register_system(cls.name, cls)
    try:
        yield
    finally:
        for cls in added:
            unregister_system(cls.name)


def bullet_system(robot: str, dt: float = 0.1, scale: Optional[float] = None) -> BulletSystem:
    """The ``BulletSystem`` of a robot of ``ROBOTS`` with its default input bounds."""
    if robot not in _SYSTEMS:
        raise BulletError(f"unknown PyBullet robot {robot!r}; known: {', '.join(ROBOTS)}")
    return _SYSTEMS[robot](dt=dt, scale=scale)


# -- the plant -------------------------------------------------------------------------------------------
class BulletPlant:
    """A PyBullet world with one robot as a ``kcpmpc.core.protocols.ScanningPlant``.

    ``system`` is the robot (``bullet_system``); ``obstacles``, ``workspace`` and ``footprint`` the
    scenario's (``from_scenario``): with a ``footprint`` (a car's, ``body_footprint``) the box
    clearance is that of its rectangle at the robot's pose (the least over its corners), else that
    of the bounding disc ``radius``. ``reset`` rebuilds the world (so a run does not depend on what the
    plant simulated before: PyBullet is deterministic for a given sequence of calls) and puts
    the robot at rest or at ``x0``'s velocities; ``apply(u)`` runs one control period (see the
    module docstring). ``judged`` holds (clearance, box clearance, contact flag) after the reset
    and after every step. ``scan()`` casts ``n_beams`` rays over 360 degrees up to ``range_max``
    with Gaussian range noise ``noise_std`` drawn from the reset's seed.
    """

    def __init__(self, system: BulletSystem, obstacles: Sequence[Obstacle] = (),
                 workspace: Optional[Workspace] = None, start: Optional[ArrayLike] = None,
                 n_beams: int = 360, range_max: float = 5.0, noise_std: float = 0.0,
                 footprint: Optional[Footprint] = None):
        self.p, self._data = require_pybullet()
        self.system = system
        self.dt = float(system.dt)
        self.substeps = max(1, int(round(self.dt * PHYSICS_HZ)))
        self._obstacles = list(obstacles)
        self.workspace = workspace
        self.footprint = footprint
        self._start = None if start is None else np.asarray(start, dtype=float)
        self.n_beams = int(check_number("n_beams", n_beams, integer=True, at_least=1))
        self.range_max = check_number("range_max", range_max, greater_than=0)
        self.noise_std = check_number("noise_std", noise_std, at_least=0)
        self._client = self.p.connect(self.p.DIRECT)
        self._k = 0
        self._heading = 0.0
        self._contact = False
        self._rng = np.random.default_rng(0)
        self.judged: List[Tuple[float, float, bool]] = []
        self._build()

    @classmethod
    def from_scenario(cls, scenario: Scenario, **options: Any) -> "BulletPlant":
        """The plant of a scenario whose system is a ``BulletSystem``: its obstacles,
        workspace and start."""
        if not isinstance(scenario.system, BulletSystem):
            raise BulletError(f"scenario {scenario.name!r}: its system {scenario.system.name!r} is "
                              f"not a PyBullet robot")
        return cls(scenario.system, scenario.obstacles, scenario.workspace, scenario.start,
                   footprint=scenario.footprint, **options)

    # -- the world ----------------------------------------------------------------------------
    def _call(self, fn, *args, **kw):
        return fn(*args, physicsClientId=self._client, **kw)

    def _build(self) -> None:
        p, c = self.p, self._call
        c(p.resetSimulation)
        c(p.setGravity, 0.0, 0.0, -9.81)
        c(p.setTimeStep, 1.0 / PHYSICS_HZ)
        c(p.setAdditionalSearchPath, self._data.getDataPath())
        c(p.loadURDF, "plane.urdf")
        spec = self.system.spec
        with _quiet():
            self.robot = c(p.loadURDF, spec.urdf, [0.0, 0.0, 1.0], globalScaling=self.system.scale)
        names = {c(p.getJointInfo, self.robot, j)[1].decode(): j for j in range(c(p.getNumJoints, self.robot))}
        self._left = [names[n] for n in spec.left]
        self._right = [names[n] for n in spec.right]
        self._steer = [names[n] for n in spec.steering]
        self._driven = [names[n] for n in spec.driven] or self._left + self._right
        links = range(-1, c(p.getNumJoints, self.robot))
        boxes = np.array([np.concatenate(c(p.getAABB, self.robot, j)) for j in links])
        self._rest_z = 1.0 - float(boxes[:, 2].min()) + 1e-4      # wheels on the plane
        corners = boxes[:, [0, 1, 3, 4]].reshape(-1, 2, 2)        # planar footprint of each link
        self.radius = float(np.max(np.linalg.norm(corners.reshape(-1, 2), axis=1)))
        self._body_box = (float(boxes[:, 0].min()), float(boxes[:, 3].max()),
                          float(np.abs(boxes[:, [1, 4]]).max()))
        self.height = float(boxes[:, 5].max() - boxes[:, 2].min())
        for j in links:  # the lidar's rays pass through the robot
            c(p.setCollisionFilterGroupMask, self.robot, j, _ROBOT_GROUP, 0xFFFF)
        for j in self._left + self._right + self._steer:  # no default motors holding the joints
            c(p.setJointMotorControl2, self.robot, j, p.VELOCITY_CONTROL, targetVelocity=0.0, force=0.0)
        self._bodies: List[Tuple[int, int]] = []  # (body, obstacle index)
        for i, ob in enumerate(self._obstacles):
            for ring in ob.outline(0.0):
                ring = np.asarray(ring, dtype=float)
                verts = np.vstack([np.column_stack([ring, np.zeros(len(ring))]),
                                   np.column_stack([ring, np.full(len(ring), OBSTACLE_HEIGHT)])])
                shape = c(p.createCollisionShape, p.GEOM_MESH, vertices=verts.tolist())
                body = c(p.createMultiBody, baseMass=0.0, baseCollisionShapeIndex=shape,
                         basePosition=[0.0, 0.0, 0.0])
                c(p.setCollisionFilterGroupMask, body, -1, _SEEN, 0xFFFF)
                self._bodies.append((body, i))
        # the moving obstacles' bodies, moved at every physics step
        self._movers = [(body, self._obstacles[i]) for body, i in self._bodies if self._obstacles[i].moving]

    def close(self) -> None:
        """Disconnect the physics client (the plant cannot run afterwards)."""
        if self._client >= 0:
            self.p.disconnect(physicsClientId=self._client)
            self._client = -1

    def __del__(self):
        try:
            self.close()
        except Exception:  # interpreter shutdown: pybullet may be gone
            pass

    @property
    def t(self) -> float:
        return self._k * self.dt

    @property
    def body_footprint(self) -> Footprint:
        """The rectangle of the robot's links at heading 0 (the union of their axis-aligned
        bounding boxes at load, about the base's position), as a ``Footprint`` covered by its
        default discs: a car's base is its rear axle, so its bounding disc ``radius`` reaches
        about twice as far behind it as its body does."""
        rear, front, half_width = self._body_box
        return Footprint(front - rear, 2.0 * half_width, (front + rear) / 2.0)

    @property
    def client(self) -> int:
        """The plant's PyBullet physics client id (-1 after ``close``)."""
        return self._client

    def _move_obstacles(self, t: float) -> None:
        for body, ob in self._movers:
            d = ob.displacement(t)
            self._call(self.p.resetBasePositionAndOrientation, body, [float(d[0]), float(d[1]), 0.0],
                       [0.0, 0.0, 0.0, 1.0])

    # -- Plant -----------------------------------------------------------------------------------
    def reset(self, x0: Optional[np.ndarray] = None, seed=None) -> np.ndarray:
        x0 = self._start if x0 is None else x0
        if x0 is None:
            raise ValueError("BulletPlant.reset: needs a state (no start was given)")
        x = np.asarray(x0, dtype=float)
        if x.shape != (self.system.n_x,):
            raise ValueError(f"BulletPlant.reset: the state must have shape ({self.system.n_x},), got {x.shape}")
        p, c = self.p, self._call
        self._build()
        yaw = float(x[2])
        c(p.resetBasePositionAndOrientation, self.robot, [x[0], x[1], self._rest_z],
          p.getQuaternionFromEuler([0.0, 0.0, yaw]))
        cos, sin = math.cos(yaw), math.sin(yaw)
        v = [cos * x[3] - sin * x[4], sin * x[3] + cos * x[4], 0.0]
        c(p.resetBaseVelocity, self.robot, v, [0.0, 0.0, x[5]])
        r = self.system.wheel_radius
        half = self.track / 2.0
        for joints, side in ((self._left, -1.0), (self._right, 1.0)):
            for j in joints:
                c(p.resetJointState, self.robot, j, 0.0, (x[3] + side * half * x[5]) / r)
        for j in self._steer:
            c(p.resetJointState, self.robot, j, float(x[6]), 0.0)
        self._k = 0
        self._heading = yaw
        self._contact = False
        self._rng = np.random.default_rng(seed)
        self._move_obstacles(0.0)
        self.judged = [self._judge()]
        return self.state()

    @property
    def track(self) -> float:
        """Distance between the left and right wheels' centres [m] (at the present pose)."""
        c = self._call
        y = [c(self.p.getLinkState, self.robot, j[0])[0] for j in (self._left, self._right)]
        return float(np.linalg.norm(np.subtract(y[0], y[1])[:2]))

    def state(self) -> np.ndarray:
        p, c = self.p, self._call
        pos, orn = c(p.getBasePositionAndOrientation, self.robot)
        yaw = p.getEulerFromQuaternion(orn)[2]
        yaw = self._heading + math.remainder(yaw - self._heading, 2.0 * math.pi)  # unwrapped
        self._heading = yaw
        lin, ang = c(p.getBaseVelocity, self.robot)
        cos, sin = math.cos(yaw), math.sin(yaw)
        x = [pos[0], pos[1], yaw, cos * lin[0] + sin * lin[1], -sin * lin[0] + cos * lin[1], ang[2]]
        if self._steer:
            x.append(float(np.mean([c(p.getJointState, self.robot, j)[0] for j in self._steer])))
        return np.array(x, dtype=float)

    def apply(self, u: np.ndarray) -> np.ndarray:
        p, c = self.p, self._call
        u = self.system.clip_input(np.asarray(u, dtype=float).reshape(self.system.n_u))
        torque = self.system.spec.torque * self.system.scale
        w = u / self.system.wheel_radius   # rim speeds to angular speeds
        if self._steer:
            speeds = {j: float(w[0]) for j in self._driven}
        else:
            speeds = {**{j: float(w[0]) for j in self._left}, **{j: float(w[1]) for j in self._right}}
        for j, speed in speeds.items():
            c(p.setJointMotorControl2, self.robot, j, p.VELOCITY_CONTROL, targetVelocity=speed, force=torque)
        for j in self._steer:
            c(p.setJointMotorControl2, self.robot, j, p.POSITION_CONTROL, targetPosition=float(u[1]),
              force=self.system.spec.torque * self.system.scale)
        obstacle_bodies = {b for b, _ in self._bodies}
        self._contact = False
        t0 = self.t
        for k in range(1, self.substeps + 1):
            self._move_obstacles(t0 + k * self.dt / self.substeps)
            c(p.stepSimulation)
            if obstacle_bodies and not self._contact:
                self._contact = any(_touches(pt) for pt in c(p.getContactPoints, bodyA=self.robot)
                                    if pt[2] in obstacle_bodies)
        self._k += 1
        self.judged.append(self._judge())
        return self.state()

    def obstacles(self) -> List[Obstacle]:
        t = self.t
        return [snapshot(ob, t) for ob in self._obstacles]

    def collided(self) -> bool:
        """Whether PyBullet reported a contact of the robot with an obstacle in the last period."""
        return self._contact

    # -- the judge -----------------------------------------------------------------------------
    def clearance(self, within: float = 100.0) -> Tuple[float, float]:
        """(obstacle, box) clearance now: PyBullet's closest distance between the robot's
        collision geometry and any obstacle body (+inf when none is within ``within`` metres),
        and the robot's bounding disc's to the workspace (+inf without one)."""
        c = self._call
        d = math.inf
        for body, _ in self._bodies:
            points = c(self.p.getClosestPoints, self.robot, body, within)
            if points:
                d = min(d, min(pt[8] for pt in points))
        pos, orn = c(self.p.getBasePositionAndOrientation, self.robot)
        if self.workspace is None:
            return d, math.inf
        if self.footprint is None:
            return d, float(self.workspace.signed_distance(np.array(pos[:2]), self.radius))
        corners = self.footprint.outline([pos[0], pos[1], self.p.getEulerFromQuaternion(orn)[2]])
        return d, float(np.min(self.workspace.signed_distance(corners, 0.0)))

    def _judge(self) -> Tuple[float, float, bool]:
        return (*self.clearance(), self._contact)

    # -- the lidar -------------------------------------------------------------------------------
    def scan(self) -> LaserScan:
        """A planar scan at the lidar's height (half the robot's height above its base)."""
        p, c = self.p, self._call
        pos, orn = c(p.getBasePositionAndOrientation, self.robot)
        yaw = self._heading
        z = pos[2] + _LIDAR_AT * self.height
        increment = 2.0 * math.pi / self.n_beams
        angles = -math.pi + increment * np.arange(self.n_beams)
        ends = np.column_stack([pos[0] + self.range_max * np.cos(angles + yaw),
                                pos[1] + self.range_max * np.sin(angles + yaw), np.full(self.n_beams, z)])
        starts = np.tile([pos[0], pos[1], z], (self.n_beams, 1))
        hits = c(p.rayTestBatch, starts.tolist(), ends.tolist(), collisionFilterMask=_SEEN)
        ranges = np.array([h[2] * self.range_max if h[0] >= 0 else math.inf for h in hits])
        if self.noise_std > 0:
            ranges = ranges + self._rng.normal(0.0, self.noise_std, self.n_beams)
        return LaserScan(angle_min=-math.pi, angle_increment=increment, ranges=ranges, range_min=0.0,
                         range_max=self.range_max, pose=np.array([pos[0], pos[1], yaw]), t=self.t,
                         noise_std=self.noise_std)


def _touches(point) -> bool:
    """Whether a point of ``getContactPoints`` is a contact: its distance (index 8) at most 0 or
    a normal force (index 9) on it. Bullet's contact manifold also keeps points of a pair a few
    millimetres apart (within its contact processing threshold) with no force: a near miss."""
    return point[8] <= 0.0 or point[9] > 0.0


@functools.lru_cache(maxsize=None)
def measured_turning_radius(robot: str, scale: float, dt: float, u_lower: Tuple[float, ...],
                            u_upper: Tuple[float, ...], seconds: float = 3.0) -> float:
    """The radius a steered robot of ``ROBOTS`` turns at on PyBullet: from rest, the top speed
    and the full steering lock to either side for ``seconds``; the radius is the median of
    speed / |yaw rate| over the second half (the steady turn), the larger side's. Measured once
    per robot, scale, period and input bounds (a few seconds of physics)."""
    system = _SYSTEMS[robot](dt=dt, u_lower=u_lower, u_upper=u_upper, scale=scale)
    plant = BulletPlant(system)
    steps = max(2, int(round(seconds / dt)))
    try:
        radii = []
        for u in ((u_upper[0], u_upper[1]), (u_upper[0], u_lower[1])):
            plant.reset(np.zeros(system.n_x))
            states = np.array([plant.apply(np.array(u)) for _ in range(steps)])[steps // 2:]
            radii.append(float(np.median(np.hypot(states[:, 3], states[:, 4])
                                         / np.maximum(np.abs(states[:, 5]), 1e-9))))
    finally:
        plant.close()
    return max(radii)


# -- data recorded on PyBullet ---------------------------------------------------------------------
class ExcitationInputs(RandomInputs):
    """Random excitation as a closed-loop ``Controller``: each command held for a random number of
    steps in ``hold``, each of its components at one of its two bounds (either with probability
    1/2) with probability ``at_bounds`` and otherwise uniform between them, drawn from ``rng``.
    ``at_bounds`` 0 is uniform excitation (``kcpmpc.models.RandomInputs``). An MPC drives mostly at
    its input bounds (a saturated turn, the top speed), where uniform commands rarely go, so a
    model fitted to uniform excitation extrapolates there; ``AT_BOUNDS`` puts a share of the
    data there."""

    def __init__(self, system: System, rng: np.random.Generator, hold: Tuple[int, int] = (1, 5),
                 at_bounds: float = AT_BOUNDS):
        super().__init__(system, rng, hold)
        self.at_bounds = check_number("at_bounds", at_bounds, at_least=0, at_most=1)

    def draw(self) -> np.ndarray:
        """The next command: each component at a bound with probability ``at_bounds``, else
        uniform between its bounds."""
        lo, hi = np.asarray(self.system.u_lower, float), np.asarray(self.system.u_upper, float)
        u = self.rng.uniform(lo, hi)
        bound = self.rng.random(len(u)) < self.at_bounds
        upper = self.rng.random(len(u)) < 0.5
        return np.where(bound, np.where(upper, hi, lo), u)


def record_bullet_data(system: BulletSystem, n_episodes: int = 60, steps: int = 50, seed: int = 0,
                       hold: Tuple[int, int] = EXCITATION_HOLD, progress: bool = False,
                       at_bounds: float = AT_BOUNDS) -> Trajectories:
    """Random excitation of the robot on an empty plane (Algorithm 1, line 1, without equations):
    each episode starts at rest at a position uniform in the default box with a uniform heading
    (``system.sample_lower``/``sample_upper``) and is driven by random commands, each held for a
    random number of steps in ``hold``, each component at a bound with probability ``at_bounds``
    and otherwise uniform in its bounds (``ExcitationInputs`` through the closed loop). Recorded:
    the measured states (heading unwrapped) and the commanded inputs. Deterministic in ``seed``:
    a recording is regenerated, not shipped."""
    check_number("n_episodes", n_episodes, integer=True, at_least=1)
    check_number("steps", steps, integer=True, at_least=1)
    controller = ExcitationInputs(system, np.random.default_rng(seed), hold, at_bounds)
    plant = BulletPlant(system)
    try:
        rng = controller.rng
        lo, hi = np.asarray(system.sample_lower), np.asarray(system.sample_upper)
        data = Trajectories()
        for _ in tqdm(range(n_episodes), disable=None if progress else True, desc=f"recording on PyBullet ({system.robot})"):
            data.append(*record_episode(controller, plant, system, rng.uniform(lo, hi), steps, seed))
    finally:
        plant.close()
    return data
