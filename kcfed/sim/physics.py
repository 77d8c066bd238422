"""One simulated assembly run in pybullet: a 6-DOF arm, a fixture, a workpiece, a controller.

The arm is ``xarm/xarm6_robot.urdf`` from ``pybullet_data`` (a stand-in for the paper's UR5),
simulated in DIRECT mode at 240 Hz and recorded every 2nd step (120 Hz): the six joint
positions and the six applied joint torques, 12 channels (the ``joint`` set). The ``task`` set
is computed from those as a cell's controller would (:meth:`Simulator._task_channels`): the tool
centre point's pose in the fixture frame and the external wrench at it, estimated from the
measured joint torques minus the controller's model of the arm and its payload, or, at a station
with a wrist force/torque sensor (``station.wrench="wrist"``), measured between flange and part
(the gripper's hold on the part, with the sensor's noise and bias) minus the payload.

The controller (one per task, shared by its four states) is a guarded, position-controlled
insertion, run at every step as damped-least-squares IK to a straight-down flange target followed
by ``POSITION_CONTROL`` with the URDF effort limits as forces (so a jammed arm saturates):

1. hold above the entry surface (the part's weight is on the wrist); rings are first carried
   sideways onto the post's axis (``traverse``),
2. approach fast, then move down at the insertion speed until the vertical contact force on
   the part reaches ``guard_force`` or the planned bottom (seat − press) is reached,
3. press ``press_depth`` further past the point of contact (bounded by the planned bottom);
   gears are turned about the tool axis while they go down (``spin``), as when meshing,
4. dwell, 5. retract twice as fast to the start height, hold.

The four states use this same controller:

- ``normal``: the part is held upright and seats; the press gives a seating-force spike;
- ``tilt``: the part is held tilted by U(tilt_min, tilt_max) × the task's ``tilt_scale``
  degrees about the tool centre point, so its lower edge lands off the hole/shaft/post and
  jams (small tilts may slide in);
- ``repeated``: a part is already seated; the new one is pressed onto it, one part-height higher;
- ``missing``: the gripper is empty; the same motion, no contact.

Every run draws a robot position error (xy and z) that shifts the whole commanded path, so even
``missing`` runs differ. The world is rebuilt for every run (``resetSimulation``) with fixed
solver settings and ``deterministicOverlappingPairs=1``, so a run depends only on its seed.

A run takes place at a :class:`~kcfed.sim.params.Station` (the reference cell by default): the
fixture is displaced by ``station.workpiece`` (the controller's whole path with it, so the joint
trajectories differ); the arm's base is mounted on the floor, a wall (base axis horizontal,
facing the fixture, :func:`base_pose`) or the ceiling (upside down), with gravity
staying world-down, so the gravity torques change sign and size and a wall mount loads joint 1;
``station.tool_mass`` is added to the flange link; with ``sensor="current"`` the recorded
torques are what a motor-current reading gives (gain, offset, gearbox friction, extra noise).
"""

from __future__ import annotations

import math
import zlib
from dataclasses import dataclass

import numpy as np

from kcfed.sim.params import (
    CHANNEL_SETS,
    RECORD_EVERY,
    SAMPLE_RATE_HZ,
    SOLVER,
    WRIST_MOMENT_LEVER,
    SimParams,
    Station,
)
from kcfed.sim.quiet import c_output_to_null

with c_output_to_null():  # pybullet prints its build time on stderr at import
    import pybullet as p
    import pybullet_data

from kcfed.sim.tasks import GEAR_SHOULDER_HEIGHT, STATES, TaskSpec

__all__ = ["Simulator", "base_pose", "run_seed", "simulate_run"]

_DT = SOLVER["fixedTimeStep"]
_G = 9.81
_ROBOT_URDF = "xarm/xarm6_robot.urdf"
_EE_LINK = 6
_JOINTS = (1, 2, 3, 4, 5, 6)
_DOWN = p.getQuaternionFromEuler((math.pi, 0.0, 0.0))
_IK_ITERATIONS = 30
_IK_CONVERGED = {"maxNumIterations": 100, "residualThreshold": 1e-10}
_HOLD_START = 0.20  # s
_DWELL = 0.25  # s
_HOLD_END = 0.15  # s
_MIN_DURATION = 1.5  # s; a run that jams at once holds at the end until then
_RAMP = 0.12  # s to reach full speed
_APPROACH_SPEEDUP = 2.5  # approach speed / insertion speed
_CLEAR = 0.010  # m, start height above the highest possible obstacle
_MAX_STEPS = 240 * 20
_WALL_ORN = tuple(p.getQuaternionFromEuler((0.0, math.pi / 2.0, 0.0)))
_CEILING_ORN = tuple(p.getQuaternionFromEuler((math.pi, 0.0, 0.0)))
#: wall mount: base axis horizontal (+x), 0.55 m above the table, 0.35 m in front of the family's
#: nominal fixture place and level with the fixture, as a wall-mounted arm faces its fixture
#: (then a vertical stroke stays in the arm's plane, as it does on the floor).
_WALL_HEIGHT, _WALL_REACH = 0.55, 0.35
#: ceiling mount: upside down, 0.65 m above the floor-mounted base's place.
_CEILING_HEIGHT = 0.65
#: joint configuration the start pose's IK begins from (else the zero configuration): hanging
#: upside down, IK from zero runs joint 2 into its limit.
_IK_START = {"ceiling": (0.0, 0.0, -1.0, 0.0, 1.0, 0.0)}
#: joint speed (rad/s) over which gearbox friction changes sign (a smoothed Coulomb model).
_FRICTION_SPEED = 0.02


def base_pose(station: Station, task: TaskSpec) -> tuple[tuple[float, float, float],
                                                     tuple[float, ...]]:
    """The arm base's (position, orientation) in the world at ``station`` for ``task``."""
    if station.mount == "wall":
        return ((task.station[0] - _WALL_REACH, task.station[1] + station.workpiece[1],
                 _WALL_HEIGHT), _WALL_ORN)
    if station.mount == "ceiling":
        return (0.0, 0.0, _CEILING_HEIGHT), _CEILING_ORN
    return (0.0, 0.0, 0.0), (0.0, 0.0, 0.0, 1.0)


def run_seed(seed: int, task: str, state: str, run: int) -> np.random.SeedSequence:
    """The seed of one run, derived from ``(seed, task, state, run)`` only."""
    return np.random.SeedSequence([seed, zlib.crc32(task.encode()), STATES.index(state), run])


@dataclass(frozen=True)
class _Draw:
    """The random values of one run (all drawn in every state, in a fixed order)."""

    err_xy: tuple[float, float]
    err_z: float
    tilt_deg: float
    tilt_azimuth: float
    mass_scale: float
    friction_scale: float
    speed_scale: float
    dwell_scale: float


def _draw(rng: np.random.Generator, params: SimParams) -> _Draw:
    err = rng.normal(0.0, 1.0, size=3)
    return _Draw(
        err_xy=(float(err[0] * params.xy_error), float(err[1] * params.xy_error)),
        err_z=float(err[2] * params.z_error),
        tilt_deg=float(rng.uniform(params.tilt_min, params.tilt_max)),
        tilt_azimuth=float(rng.uniform(0.0, 2.0 * math.pi)),
        mass_scale=float(1.0 + rng.uniform(-params.mass_jitter, params.mass_jitter)),
        friction_scale=float(1.0 + rng.uniform(-params.friction_jitter, params.friction_jitter)),
        speed_scale=float(1.0 + rng.uniform(-params.speed_jitter, params.speed_jitter)),
        dwell_scale=float(1.0 + rng.uniform(-params.speed_jitter, params.speed_jitter)),
    )


# --- geometry ---------------------------------------------------------------------------------

_Shape = tuple[int, list[float], list[float], list[float], float, float]
# (geom type, half extents, position, orientation quaternion, radius, length)


def _box(half: tuple[float, float, float], pos: tuple[float, float, float],
         yaw: float = 0.0) -> _Shape:
    return (p.GEOM_BOX, list(half), list(pos), list(p.getQuaternionFromEuler((0, 0, yaw))),
            0.0, 0.0)


def _cylinder(radius: float, length: float, pos: tuple[float, float, float]) -> _Shape:
    return (p.GEOM_CYLINDER, [0, 0, 0], list(pos), [0, 0, 0, 1], radius, length)


def _polygon_ring(sides: int, r_in: float, r_out: float, height: float, z: float,
                  phase: float = 0.0) -> list[_Shape]:
    """``sides`` boxes whose inner faces form a regular polygon with inscribed radius r_in."""
    t = r_out - r_in
    half_w = r_out * math.tan(math.pi / sides)
    shapes = []
    for k in range(sides):
        a = phase + 2.0 * math.pi * k / sides
        rc = r_in + t / 2.0
        shapes.append(_box((t / 2.0, half_w, height / 2.0),
                           (rc * math.cos(a), rc * math.sin(a), z), yaw=a))
    return shapes


def _compound(client: int, shapes: list[_Shape]) -> int:
    if len(shapes) > 16:  # pybullet drops the rest silently
        raise ValueError(f"a compound holds at most 16 shapes, got {len(shapes)}")
    return p.createCollisionShapeArray(
        shapeTypes=[s[0] for s in shapes],
        halfExtents=[s[1] for s in shapes],
        collisionFramePositions=[s[2] for s in shapes],
        collisionFrameOrientations=[s[3] for s in shapes],
        radii=[s[4] for s in shapes],
        lengths=[s[5] for s in shapes],
        physicsClientId=client,
    )


def _part_shapes(task: TaskSpec) -> list[_Shape]:
    """The workpiece around its own centre (mid-height, on its axis)."""
    h = task.height
    if task.family == "peg":
        if task.sides == 0:
            return [_cylinder(task.outer, h, (0, 0, 0))]
        return [_box((task.outer, task.outer, h / 2.0), (0, 0, 0))]
    if task.family == "gear":
        hub = task.inner + 0.55 * (task.outer - task.inner)
        shapes = _polygon_ring(task.sides, task.inner, hub, h, 0.0)
        tooth_len = task.outer - hub
        for k in range(task.teeth):
            a = 2.0 * math.pi * (k + 0.5) / task.teeth
            rc = hub + tooth_len / 2.0 - 0.001
            shapes.append(_box((tooth_len / 2.0 + 0.001, 0.0035, h / 2.0),
                               (rc * math.cos(a), rc * math.sin(a), 0.0), yaw=a))
        return shapes
    return _polygon_ring(task.sides, task.inner, task.outer, h, 0.0)


def _fixture_shapes(task: TaskSpec) -> list[_Shape]:
    """The fixture around its station, positions relative to (x, y, 0)."""
    floor_half = 0.006
    base = _box((0.05, 0.05, floor_half), (0, 0, task.base_z - floor_half))
    if task.family == "peg":
        sides = 8 if task.sides == 0 else task.sides
        r_in = task.outer + task.clearance
        walls = _polygon_ring(sides, r_in, r_in + 0.025, task.depth,
                              task.base_z + task.depth / 2.0)
        return [base, *walls]
    if task.family == "gear":
        shoulder = _cylinder(task.inner + 0.006, GEAR_SHOULDER_HEIGHT,
                             (0, 0, task.base_z + GEAR_SHOULDER_HEIGHT / 2.0))
        shaft = _cylinder(task.inner - task.clearance, task.depth,
                          (0, 0, task.seat_z + task.depth / 2.0))
        return [base, shoulder, shaft]
    post = _cylinder(task.inner - task.clearance, task.depth,
                     (0, 0, task.base_z + task.depth / 2.0))
    return [base, post]


# --- the simulator ----------------------------------------------------------------------------


class Simulator:
    """A pybullet DIRECT client that simulates runs one after the other.

    The world is rebuilt for every run, so a run's recording depends only on its arguments.
    Close it (or use it as a context manager) to disconnect.
    """

    def __init__(self) -> None:
        self._client = p.connect(p.DIRECT)
        #: diagnostics of the last run (not recorded): ``contact_height`` is the height (m) above
        #: the seat at which the guard saw contact (NaN: no contact).
        self.last_info: dict[str, float] = {}
        # the last run's arm, fixture place and joint velocities (for the task channels)
        self._robot, self._fixture_pos = -1, (0.0, 0.0, 0.0)
        self._velocities = np.empty((0, 6))
        # the last run's wrench on the part at the TCP in the tool frame (wrist stations only)
        self._wrist = np.empty((0, 6))
        p.setAdditionalSearchPath(pybullet_data.getDataPath(), physicsClientId=self._client)

    def close(self) -> None:
        if self._client >= 0:
            p.disconnect(physicsClientId=self._client)
            self._client = -1

    def __enter__(self) -> Simulator:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def run(self, task: TaskSpec, state: str, params: SimParams,
            seed: np.random.SeedSequence, station: Station | None = None,
            channels: str = "joint") -> np.ndarray:
        """Simulate one run; returns a float32 array (T, 12) of the channel set ``channels``:
        ``joint``: q1..q6 (rad), tau1..tau6 (N·m); ``task``: the TCP pose in the fixture frame
        and the estimated external wrench in the tool frame (:meth:`_task_channels`)."""
        if state not in STATES:
            raise ValueError(f"unknown state {state!r}; known: {', '.join(STATES)}")
        if channels not in CHANNEL_SETS:
            raise ValueError(f"channels must be one of {', '.join(CHANNEL_SETS)}, "
                             f"got {channels!r}")
        station = station or Station()
        rng = np.random.default_rng(seed)
        draw = _draw(rng, params)
        raw = self._simulate(task, state, params, draw, station)
        noise = rng.normal(0.0, 1.0, size=raw.shape)
        noise[:, :6] *= params.position_noise
        noise[:, 6:] *= params.torque_noise
        out = raw + noise
        if station.sensor == "current":
            out[:, 6:] = _current_torque(raw, station) + noise[:, 6:] + rng.normal(
                0.0, station.current_noise, size=(raw.shape[0], 6))
        if channels == "task":
            wrist = None
            if station.wrench == "wrist":
                sigma = station.wrist_noise * np.array([1.0] * 3 + [WRIST_MOMENT_LEVER] * 3)
                wrist = self._wrist + np.asarray(station.wrist_bias) + sigma * rng.normal(
                    0.0, 1.0, size=self._wrist.shape)
            out = self._task_channels(out, task, wrist)
        return out.astype(np.float32)

    def _task_channels(self, measured: np.ndarray, task: TaskSpec,
                       wrist: np.ndarray | None = None) -> np.ndarray:
        """The last run's task channels from its measured joint channels (T, 12): what the
        controller computes from its encoders and its torque measurement.

        Pose: forward kinematics of the measured joint positions, the TCP (``task.grasp`` along
        the flange's axis) in the fixture frame (origin at the fixture's foot, z down the
        insertion axis, x along the world's x; the tool's nominal orientation is the identity
        there), orientation as a rotation vector. Wrench: the joint torques the controller's
        model does not explain, ``J^{-T} (tau_measured - tau_model(q, qd, qdd))``, at the TCP,
        minus the configured payload's weight, in the tool frame (:func:`_payload_wrench`).
        ``tau_model`` is pybullet's inverse dynamics of the station's arm (its mounting, its tool
        mass) at the measured positions and the simulated joint velocities (the controller's
        filtered velocity estimate), the accelerations their differences. ``wrist`` (T, 6): the
        wrench a wrist sensor measured (tool frame, about the TCP) replaces the estimate; the
        payload is taken off it the same way.
        """
        c, robot = self._client, self._robot
        q_meas, tau_meas = measured[:, :6], measured[:, 6:]
        qd = self._velocities
        qdd = np.gradient(qd, 1.0 / SAMPLE_RATE_HZ, axis=0)
        fix_pos, fix_orn = p.invertTransform(self._fixture_pos, _DOWN)
        # pybullet's inverse dynamics and Jacobian work in the base's frame: give them the
        # world's gravity in that frame (the run is over, nothing is stepped any more) and turn
        # the wrench they give out of it.
        base_orn = p.getBasePositionAndOrientation(robot, physicsClientId=c)[1]
        base_rot = np.asarray(p.getMatrixFromQuaternion(base_orn)).reshape(3, 3)
        p.setGravity(*(base_rot.T @ np.array([0.0, 0.0, -_G])), physicsClientId=c)
        n = measured.shape[0]
        jac, model, rot = np.empty((n, 6, 6)), np.empty((n, 6)), np.empty((n, 3, 3))
        out = np.empty_like(measured)
        zero = [0.0] * 6
        for k in range(n):
            qk = [float(v) for v in q_meas[k]]
            for j, v in zip(_JOINTS, qk, strict=True):
                p.resetJointState(robot, j, v, physicsClientId=c)
            ls = p.getLinkState(robot, _EE_LINK, computeForwardKinematics=True,
                                physicsClientId=c)
            tcp, orn = p.multiplyTransforms(ls[4], ls[5], (0.0, 0.0, task.grasp),
                                            (0, 0, 0, 1))
            rot[k] = np.reshape(p.getMatrixFromQuaternion(orn), (3, 3))
            local_pos, local_orn = p.multiplyTransforms(fix_pos, fix_orn, tcp, orn)
            out[k, :3] = local_pos
            out[k, 3:6] = _rotation_vector(local_orn)
            if wrist is not None:
                continue
            # calculateJacobian takes the point in the link's centre-of-mass frame.
            com_inv = p.invertTransform(ls[2], ls[3])
            local, _ = p.multiplyTransforms(*com_inv, (0.0, 0.0, task.grasp), (0, 0, 0, 1))
            lin, ang = p.calculateJacobian(robot, _EE_LINK, list(local), qk, zero, zero,
                                           physicsClientId=c)
            jac[k, :3], jac[k, 3:] = lin, ang
            model[k] = p.calculateInverseDynamics(robot, qk, [float(v) for v in qd[k]],
                                                  [float(v) for v in qdd[k]], physicsClientId=c)
        # rot is the tool in the base frame
        rot = np.einsum("ij,njk->nik", base_rot.T, rot)
        tool = np.transpose(rot, (0, 2, 1))
        if wrist is not None:
            out[:, 6:] = wrist
        else:
            # the wrench in the base frame, then in the tool's
            wrench = np.linalg.solve(np.transpose(jac, (0, 2, 1)),
                                     (tau_meas - model)[:, :, None])
            out[:, 6:9] = (tool @ wrench[:, :3])[:, :, 0]
            out[:, 9:] = (tool @ wrench[:, 3:])[:, :, 0]
        out[:, 6:] -= _payload_wrench(task, tool @ base_rot.T)
        return out

    def _simulate(self, task: TaskSpec, state: str, params: SimParams,
                  draw: _Draw, station: Station) -> np.ndarray:
        c = self._client
        p.resetSimulation(physicsClientId=c)
        p.setPhysicsEngineParameter(**SOLVER, physicsClientId=c)
        p.setGravity(0, 0, -_G, physicsClientId=c)
        base_pos, base_orn = base_pose(station, task)
        robot = p.loadURDF(_ROBOT_URDF, basePosition=base_pos, baseOrientation=base_orn,
                           useFixedBase=True, physicsClientId=c)
        for link in range(-1, p.getNumJoints(robot, physicsClientId=c)):
            p.setCollisionFilterGroupMask(robot, link, 0, 0, physicsClientId=c)
        limits = [p.getJointInfo(robot, j, physicsClientId=c)[10] for j in _JOINTS]
        if station.tool_mass > 0:
            # The tool's mass as a point mass at the flange link's centre of mass.
            link_mass = p.getDynamicsInfo(robot, _EE_LINK, physicsClientId=c)[0]
            p.changeDynamics(robot, _EE_LINK, mass=link_mass + station.tool_mass,
                             physicsClientId=c)
        for j, q in zip(_JOINTS, _IK_START.get(station.mount, ()), strict=False):
            p.resetJointState(robot, j, q, physicsClientId=c)

        # Off the floor the arm's joints share the vertical stroke differently and 30 IK
        # iterations leave millimetres of error (more than the clearance): iterate to converge.
        ik_opts: dict[str, float] = ({"maxNumIterations": _IK_ITERATIONS}
                                     if station.mount == "floor" else _IK_CONVERGED)
        sx, sy = task.station
        wx, wy, wz = station.workpiece
        sx, sy = sx + wx, sy + wy
        fixture = p.createMultiBody(0.0, _compound(c, _fixture_shapes(task)), -1, [sx, sy, wz],
                                    physicsClientId=c)
        p.changeDynamics(fixture, -1, lateralFriction=task.friction, physicsClientId=c)

        # Commanded path of the tool centre point (TCP); the robot's error shifts all of it.
        h = task.height
        tcp_x = sx + task.tcp_radius + draw.err_xy[0]
        tcp_y = sy + draw.err_xy[1]
        z_near = task.entry_z + wz + task.approach + h + draw.err_z
        # Start above the highest thing the part could meet (a seated part sticking out).
        z_start = max(task.entry_z, task.seat_z + h) + wz + _CLEAR + h + draw.err_z
        z_bottom = task.seat_z + wz + h - params.press_depth + draw.err_z

        def flange(z_tcp: float, y_off: float = 0.0) -> list[float]:
            return [tcp_x, tcp_y + y_off, z_tcp + task.grasp]

        # Start pose: converge IK from the default configuration, then reset the joints there.
        for _ in range(4):
            q0 = p.calculateInverseKinematics(robot, _EE_LINK, flange(z_start, task.traverse),
                                              _DOWN,
                                              maxNumIterations=100, residualThreshold=1e-9,
                                              physicsClientId=c)
            for j, q in zip(_JOINTS, q0, strict=True):
                p.resetJointState(robot, j, q, physicsClientId=c)

        part, hold = -1, -1
        if state != "missing":
            part, hold = self._grasp_part(robot, task, state, draw,
                                          (tcp_x, tcp_y + task.traverse, z_start))
        wrist = station.wrench == "wrist"
        contact_bodies = [part] if part >= 0 else []
        if state == "repeated":
            seated = p.createMultiBody(task.mass, _compound(c, _part_shapes(task)), -1,
                                       [sx, sy, task.seat_z + wz + h / 2.0],
                                       physicsClientId=c)
            p.changeDynamics(seated, -1, lateralFriction=task.friction, physicsClientId=c)

        speed = task.speed * draw.speed_scale
        phase, phase_t, z_cmd, z_press = "hold", 0.0, z_start, z_bottom
        y_off, yaw = task.traverse, 0.0
        rows: list[list[float]] = []
        velocities: list[list[float]] = []
        wrenches: list[np.ndarray] = []
        info: dict[str, float] = {"contact_height": math.nan}
        self.last_info = info
        for step in range(_MAX_STEPS):
            if phase == "hold" and phase_t >= _HOLD_START:
                phase, phase_t = ("traverse" if y_off > 0 else "approach"), 0.0
            elif phase == "traverse":
                y_off -= _APPROACH_SPEEDUP * speed * min(1.0, phase_t / _RAMP) * _DT
                if y_off <= 0.0:
                    y_off, phase, phase_t = 0.0, "approach", 0.0
            elif phase in ("approach", "insert"):
                if phase == "approach" and z_cmd <= z_near:
                    phase = "insert"
                if phase == "insert":
                    yaw += task.spin * _DT
                fast = _APPROACH_SPEEDUP if phase == "approach" else 1.0
                z_cmd -= fast * speed * min(1.0, phase_t / _RAMP) * _DT
                if self._contact_force_z(contact_bodies) >= params.guard_force:
                    info["contact_height"] = z_cmd - draw.err_z - (task.seat_z + wz + h)
                    z_press = max(z_bottom, z_cmd - params.press_depth)
                    phase = "press"
                elif z_cmd <= z_bottom:
                    z_cmd, phase, phase_t = z_bottom, "dwell", 0.0
            elif phase == "press":
                z_cmd -= speed * _DT
                yaw += task.spin * _DT
                if z_cmd <= z_press:
                    z_cmd, phase, phase_t = z_press, "dwell", 0.0
            elif phase == "dwell" and phase_t >= _DWELL * draw.dwell_scale:
                phase, phase_t = "retract", 0.0
            elif phase == "retract":
                z_cmd += 2.0 * speed * min(1.0, phase_t / _RAMP) * _DT
                yaw = max(0.0, yaw - 2.0 * task.spin * _DT)
                if z_cmd >= z_start:
                    z_cmd, phase, phase_t = z_start, "end", 0.0
            elif phase == "end" and phase_t >= _HOLD_END and step * _DT >= _MIN_DURATION:
                break
            phase_t += _DT

            orn = _DOWN if yaw == 0.0 else p.getQuaternionFromEuler((math.pi, 0.0, yaw))
            q_target = p.calculateInverseKinematics(robot, _EE_LINK, flange(z_cmd, y_off), orn,
                                                    **ik_opts,
                                                    physicsClientId=c)
            p.setJointMotorControlArray(robot, _JOINTS, p.POSITION_CONTROL,
                                        targetPositions=q_target, forces=limits,
                                        physicsClientId=c)
            p.stepSimulation(physicsClientId=c)
            if step % RECORD_EVERY == 0:
                js = p.getJointStates(robot, _JOINTS, physicsClientId=c)
                rows.append([s[0] for s in js] + [s[3] for s in js])
                velocities.append([s[1] for s in js])
                if wrist:
                    wrenches.append(self._hold_wrench(robot, task, part, hold))
        self._robot, self._fixture_pos = robot, (sx, sy, wz)
        self._velocities = np.asarray(velocities, dtype=np.float64)
        self._wrist = np.asarray(wrenches, dtype=np.float64).reshape(-1, 6)
        return np.asarray(rows, dtype=np.float64)

    def _hold_wrench(self, robot: int, task: TaskSpec, part: int, hold: int) -> np.ndarray:
        """The wrench the gripper exerts on the part (force; moment about the TCP), in the
        tool frame: what a wrist sensor between flange and part reads, the tool's own weight
        tared. Zero with an empty gripper (``part < 0``)."""
        if part < 0:
            return np.zeros(6)
        c = self._client
        # pybullet: the force the part puts on the flange, in the world frame, and the moment
        # about the part's centre of mass, in the part's frame
        react = np.asarray(p.getConstraintState(hold, physicsClientId=c), dtype=np.float64)
        com, com_orn = p.getBasePositionAndOrientation(part, physicsClientId=c)
        ls = p.getLinkState(robot, _EE_LINK, computeForwardKinematics=True, physicsClientId=c)
        tcp, orn = p.multiplyTransforms(ls[4], ls[5], (0.0, 0.0, task.grasp), (0, 0, 0, 1))
        force = -react[:3]
        part_rot = np.reshape(p.getMatrixFromQuaternion(com_orn), (3, 3))
        moment = -(part_rot @ react[3:]) + np.cross(np.subtract(com, tcp), force)
        to_tool = np.reshape(p.getMatrixFromQuaternion(orn), (3, 3)).T
        return np.concatenate([to_tool @ force, to_tool @ moment])

    def _grasp_part(self, robot: int, task: TaskSpec, state: str, draw: _Draw,
                    tcp: tuple[float, float, float]) -> tuple[int, int]:
        """Create the workpiece in the gripper (tilted about the TCP in ``tilt``); returns the
        part's body and the constraint that holds it."""
        c = self._client
        if state == "tilt":
            axis_a = draw.tilt_azimuth
            rot = p.getQuaternionFromAxisAngle((math.cos(axis_a), math.sin(axis_a), 0.0),
                                               math.radians(draw.tilt_deg * task.tilt_scale))
        else:
            rot = (0.0, 0.0, 0.0, 1.0)
        # Part centre relative to the TCP, rotated about the TCP.
        centre, orn = p.multiplyTransforms(tcp, rot, (-task.tcp_radius, 0.0, -task.height / 2.0),
                                           (0, 0, 0, 1))
        part = p.createMultiBody(task.mass * draw.mass_scale, _compound(c, _part_shapes(task)),
                                 -1, centre, orn, physicsClientId=c)
        p.changeDynamics(part, -1, lateralFriction=task.friction * draw.friction_scale,
                         physicsClientId=c)
        # Constraint frames are relative to the link's centre of mass (not the URDF link frame).
        ls = p.getLinkState(robot, _EE_LINK, computeForwardKinematics=True, physicsClientId=c)
        inv_pos, inv_orn = p.invertTransform(ls[0], ls[1])
        rel_pos, rel_orn = p.multiplyTransforms(inv_pos, inv_orn, centre, orn)
        cid = p.createConstraint(robot, _EE_LINK, part, -1, p.JOINT_FIXED, (0, 0, 0), rel_pos,
                                 (0, 0, 0), rel_orn, physicsClientId=c)
        p.changeConstraint(cid, maxForce=2000.0, physicsClientId=c)
        return part, cid

    def _contact_force_z(self, bodies: list[int]) -> float:
        """Vertical contact force on the held part (what a wrist force sensor would read)."""
        total = 0.0
        for body in bodies:
            for cp in p.getContactPoints(bodyA=body, physicsClientId=self._client):
                total += cp[9] * abs(cp[7][2])
        return total


def _payload_wrench(task: TaskSpec, world_to_tool: np.ndarray) -> np.ndarray:
    """The wrench (force, moment about the TCP; tool frame) the tool exerts to hold the
    configured part payload still, per sample (``world_to_tool``: (T, 3, 3)): the part's nominal
    mass at its nominal centre. A program sets the payload when the gripper closes, so it is
    there in every state (an empty gripper reads as the missing part's weight)."""
    force = world_to_tool @ np.array([0.0, 0.0, task.mass * _G])
    centre = np.array([-task.tcp_radius, 0.0, task.height / 2.0])
    return np.concatenate([force, np.cross(centre, force)], axis=1)


def _rotation_vector(quat: tuple[float, ...]) -> np.ndarray:
    """The rotation vector (axis × angle, angle in [0, π]) of an ``(x, y, z, w)`` quaternion."""
    v, w = np.asarray(quat[:3], dtype=np.float64), float(quat[3])
    if w < 0:
        v, w = -v, -w
    s = float(np.linalg.norm(v))
    if s < 1e-12:
        return 2.0 * v
    return v * (2.0 * math.atan2(s, w) / s)


def _current_torque(raw: np.ndarray, station: Station) -> np.ndarray:
    """The joint torques of ``raw`` as a motor-current reading gives them (before noise): the
    motor also carries the gearbox's friction against the joint's motion, and the current is
    converted with a torque constant that is off by ``torque_gain`` and read with an offset."""
    velocity = np.gradient(raw[:, :6], 1.0 / SAMPLE_RATE_HZ, axis=0)
    friction = np.asarray(station.friction) * np.tanh(velocity / _FRICTION_SPEED)
    return np.asarray(station.torque_gain) * (raw[:, 6:] + friction) + np.asarray(
        station.torque_offset)


def simulate_run(task: TaskSpec, state: str, params: SimParams, seed: int, run: int,
                 station: Station | None = None) -> np.ndarray:
    """Simulate run ``run`` of ``task`` in ``state`` (a fresh client; see :class:`Simulator`)."""
    with Simulator() as sim:
        return sim.run(task, state, params, run_seed(seed, task.name, state, run), station)
