"""The apparatus in SAPIEN (paper, section 3 and figure 1).

One Puma 560 holds the BiSight-like head still; the other moves the target plate on an arc
about the head's pan axis, at a commanded radius (134 cm for sinusoids, 137 cm for ramps),
with the plate facing the pan axis. Physics runs on SAPIEN's CPU PhysX; the pan axis
follows the paper's actuation model (sim/motor.py), which sets the pan joint each step.

The scene is stepped at the world's tick (565 Hz); PhysX, which only moves the target arm,
steps every `arm_ticks`-th tick by that many ticks' time. Each PhysX step is taken at the
start of its interval (its drive targets are known then: the world sends the drives what
they would get at the interval's last tick), so the state at the interval's end exists
before the ticks inside it, and the plate's pose at those ticks is interpolated between
the interval's two states: position linearly, rotation by normalized quaternion lerp. That
is causal (nothing a tick shows depends on a command given after the interval began) and,
unlike extrapolating from the newest state, continuous, with a quarter of the error
(a h^2 / 8 against a h^2 / 2 for an acceleration a over a step h).

World frame: z up; at pan 0 the camera looks along +x. Arc angles and pan angles are about
the pan axis, counter-clockwise seen from above, 0 along +x.

The lens's nodal point sits `nodal_offset_m` along the optical axis from the pan axis
(negative: behind it). A target at radius R then appears at a visual angle
K_V x (target - pan) for small errors, with K_V = R / (R - offset); the default, -0.1489 m,
gives the paper's K_V = 0.9 at R = 1.34 m.
"""

from __future__ import annotations

import math
import re
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import sapien

from protocol.config import PHYSICS_RATE_HZ as PHYSICS_RATE_HZ
from sim.assets import DEFAULT_NODAL_OFFSET_M, PLATE_OFFSET_M, TARGET_PLATE_M
from sim.puma560 import JOINT_LIMITS_DEG
from sim.urdf import ASSETS, CAMERA_LINK, PAN_JOINT, TARGET_LINK

FloatArray = npt.NDArray[np.float64]
_ALL_JOINTS = np.ones(6, dtype=np.int32)  # the IK moves every joint of the target arm
NEWTON_ITERATIONS = 10  # a warm-started IK's full Newton steps, before it falls back to CLIK
NEWTON_REACH_RAD = 0.1  # a Newton solve that moved a joint further took another branch


class ReachError(ValueError):
    """An arc point the target arm cannot reach within its joint limits."""


@dataclass(frozen=True, slots=True, kw_only=True)
class SceneLayout:
    """Where things stand. Not in the paper beyond the radii: documented choices."""

    camera_arm_q_deg: tuple[float, ...] = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0)  # flange up
    # The target arm faces the head from beyond the arc, on a 0.45 m platform.
    target_arm_reach_m: float = 0.58  # horizontal distance from its base axis to the arc
    target_arm_platform_m: float = 0.45
    nominal_radius_m: float = 1.355
    nodal_offset_m: float = DEFAULT_NODAL_OFFSET_M
    plate_size_m: float = TARGET_PLATE_M
    plate_offset_m: float = PLATE_OFFSET_M
    drive_stiffness: float = 2.0e4
    drive_damping: float = 1.0e3
    ik_tolerance_m: float = 1e-6


@dataclass
class _Arms:
    camera: Any
    target: Any
    pinocchio: Any
    target_link_index: int
    pan_index: int
    camera_link: Any
    target_link: Any
    pan_link: Any
    camera_q: FloatArray = field(default_factory=lambda: np.zeros(7))
    target_joints: list[Any] = field(default_factory=list)  # looked up once: set every step


def _load_urdf(loader: Any, path: Path, keep_visuals: bool) -> Any:
    """Load a URDF; without a renderer SAPIEN refuses <visual> elements, so strip them."""
    if keep_visuals:
        return loader.load(str(path))
    text = re.sub(r"<visual>.*?</visual>", "", path.read_text(encoding="utf-8"), flags=re.S)
    with tempfile.NamedTemporaryFile("w", suffix=".urdf", delete=False) as stripped:
        stripped.write(text)
    try:
        return loader.load(stripped.name)
    finally:
        Path(stripped.name).unlink()


class FixationScene:
    """The two arms, the head and the target in a SAPIEN scene, stepped at `rate_hz`, its
    PhysX every `arm_ticks`-th step (module docstring). The head's arm stays in PhysX with a
    renderer (None), or as `head_in_physx` says."""

    def __init__(self, layout: SceneLayout | None = None, *, rate_hz: float = PHYSICS_RATE_HZ,
                 arm_ticks: int = 1, render_system: Any = None,
                 head_in_physx: bool | None = None) -> None:
        if arm_ticks < 1:
            raise ValueError(f"arm_ticks must be at least 1, not {arm_ticks!r}")
        self.layout = layout or SceneLayout()
        self.dt_s = 1.0 / rate_hz
        self.arm_ticks = arm_ticks
        self.physics_dt_s = arm_ticks / rate_hz
        systems = [sapien.physx.PhysxCpuSystem()]
        if render_system is not None:
            systems.append(render_system)
        self.scene = sapien.Scene(systems)
        self.scene.set_timestep(self.physics_dt_s)
        # Ticks since the last PhysX step (at arm_ticks the next tick steps it), and the
        # plate's pose (position, wxyz quaternion) where that step began: None after a
        # placement (at rest: nothing to interpolate).
        self._ticks_in = arm_ticks
        self._pose_then: tuple[list[float], list[float]] | None = None
        loader = self.scene.create_urdf_loader()
        loader.fix_root_link = True
        keep = render_system is not None
        camera = _load_urdf(loader, ASSETS / "puma560_camera.urdf", keep)
        target = _load_urdf(loader, ASSETS / "puma560_target.urdf", keep)
        self._target_pose: FloatArray | None = None  # read since the last step
        self._velocity_targets: list[float] = []  # the target arm's drives', as last set
        self._arms = self._place(camera, target)
        if head_in_physx is None:
            head_in_physx = render_system is not None
        if not head_in_physx:
            # Nothing reads the head's links without a renderer (the camera's pose comes from
            # the pan angle: camera_pose), and PhysX would step its undriven arm as it falls
            # under gravity, at half the cost of each step.
            self.scene.remove_articulation(camera)
        self.target_q = self._initial_target_q()
        self._set_target_joints(self.target_q, hard=True)
        self.pan_deg = 0.0

    # --- layout ---------------------------------------------------------------------------

    def _place(self, camera: Any, target: Any) -> _Arms:
        lay = self.layout
        camera.set_root_pose(sapien.Pose())
        camera_q = np.zeros(camera.dof)
        camera_q[:6] = np.radians(lay.camera_arm_q_deg)
        pan_index = [j.name for j in camera.get_active_joints()].index(PAN_JOINT)
        camera.set_qpos(camera_q)
        pan_link = camera.get_active_joints()[pan_index].child_link
        axis = pan_link.entity_pose.to_transformation_matrix()
        if abs(axis[2, 2] - 1.0) > 1e-6:
            raise ValueError("the camera arm's configuration does not hold the pan axis vertical")
        self.pan_axis_m = axis[:3, 3].copy()
        # The pan link's pose at pan 0: its rotation's rows, and its x and y (camera_pose).
        pan_zero = np.asarray(axis, dtype=np.float64)
        self._pan_zero_rows = (*(tuple(row) for row in pan_zero[:3, :3].tolist()),
                               tuple(pan_zero[:2, 3].tolist()))
        cam_link = camera.find_link_by_name(CAMERA_LINK)
        self.camera_height_m = float(cam_link.entity_pose.p[2])
        # The target arm: base beyond the arc on the +x side, facing back at the head.
        base = np.eye(4)
        base[:3, :3] = _rot_z(math.pi)
        base[:3, 3] = [self.pan_axis_m[0] + lay.nominal_radius_m + lay.target_arm_reach_m,
                       self.pan_axis_m[1], lay.target_arm_platform_m]
        target.set_root_pose(sapien.Pose(base))
        self._target_base = base
        self._base_inverse = np.linalg.inv(base)  # each IK's goal is in the arm's base frame
        for joint in target.get_active_joints():
            joint.set_drive_property(lay.drive_stiffness, lay.drive_damping, force_limit=1e4)
        links = target.get_links()
        index = [link.name for link in links].index(TARGET_LINK)
        return _Arms(camera=camera, target=target, pinocchio=target.create_pinocchio_model(),
                     target_link_index=index, pan_index=pan_index, camera_link=cam_link,
                     target_link=links[index], pan_link=pan_link, camera_q=camera_q,
                     target_joints=list(target.get_active_joints()))

    def _initial_target_q(self) -> FloatArray:
        # A posture with the wrist bent well away from its singularity (joint 5 at -81 deg),
        # found by a search over starting points: over +-20 deg of arc no joint moves more
        # than ~4 deg per degree of arc (6 at the ends), inside every limit.
        guess = np.radians([16.8, -19.6, 10.3, -17.0, -81.1, 92.7])
        return self.solve_arc(0.0, self.layout.nominal_radius_m, initial_q=guess)

    # --- the target arm ---------------------------------------------------------------------

    def arc_pose(self, arc_deg: float, radius_m: float) -> FloatArray:
        """The target plate's pose at an arc point: at the camera's height, facing the pan
        axis, its texture upright as the camera sees it."""
        a = math.radians(arc_deg)
        c, s = math.cos(a), math.sin(a)
        # Columns: the camera's right, up, and toward the axis (as one literal: this runs
        # for every 250 Hz setpoint; the centre is summed in the pan axis's float32, as it was).
        return np.array([[s, 0.0, -c, self.pan_axis_m[0] + radius_m * c],
                         [-c, 0.0, -s, self.pan_axis_m[1] + radius_m * s],
                         [0.0, 1.0, -0.0, self.camera_height_m],
                         [0.0, 0.0, 0.0, 1.0]])

    def solve_arc(self, arc_deg: float, radius_m: float,
                  initial_q: FloatArray | None = None) -> FloatArray:
        """Joint angles that put the plate at the arc point (inverse kinematics, warm-started
        from `initial_q` or the current target); ReachError if out of reach or limits."""
        arms = self._arms
        goal = self._base_inverse @ self.arc_pose(arc_deg, radius_m)
        start = self.target_q if initial_q is None else initial_q
        ik, pose, eps = arms.pinocchio.compute_inverse_kinematics, sapien.Pose(goal), \
            self.layout.ik_tolerance_m
        # From a start near the goal (each setpoint from the one before), full Newton steps
        # reach the tolerance in 2-3 iterations where CLIK's default 0.1 steps take ~60 (5x
        # the time); from afar, or where they do not converge, CLIK's small steps.
        q, ok, _ = ik(arms.target_link_index, pose, initial_qpos=start, active_qmask=_ALL_JOINTS,
                      eps=eps, max_iterations=NEWTON_ITERATIONS, dt=1.0)
        q = np.asarray(q, dtype=np.float64)
        # (the checks in plain floats: numpy's overhead on 6 numbers was most of their cost)
        if not ok or max(abs(a - b) for a, b in zip(q.tolist(), np.asarray(start).tolist(),
                                                    strict=True)) > NEWTON_REACH_RAD:
            q, ok, _ = ik(arms.target_link_index, pose, initial_qpos=start,
                          active_qmask=_ALL_JOINTS, eps=eps, max_iterations=200)
            q = np.asarray(q, dtype=np.float64)
        arms.pinocchio.compute_forward_kinematics(q)
        reached_m = arms.pinocchio.get_link_pose(arms.target_link_index).p
        miss_m = math.dist(reached_m.tolist(), goal[:3, 3].tolist())
        if not ok or miss_m > 1e-4:
            raise ReachError(f"arc point {arc_deg:g} deg at {radius_m:g} m is out of the "
                             f"target arm's reach (misses by {miss_m * 1000:.1f} mm)")
        if not all(lo <= math.degrees(value) <= hi
                   for value, (lo, hi) in zip(q.tolist(), JOINT_LIMITS_DEG, strict=True)):
            for i, (value, (lo, hi)) in enumerate(zip(np.degrees(q), JOINT_LIMITS_DEG,
                                                      strict=True), 1):
                if not lo <= value <= hi:
                    raise ReachError(f"arc point {arc_deg:g} deg at {radius_m:g} m needs joint "
                                     f"{i} at {value:.1f} deg, outside its limits [{lo}, {hi}] "
                                     "deg")
        return q

    def _set_target_joints(self, q: FloatArray, *, hard: bool = False,
                           qd: FloatArray | None = None) -> None:
        arm = self._arms.target
        if hard:
            arm.set_qpos(q)
            arm.set_qvel(np.zeros(6))
            self._target_pose = None
            self._pose_then = None
        q = np.asarray(q, dtype=np.float64)
        joints = self._arms.target_joints
        for joint, angle in zip(joints, q.tolist(), strict=True):
            joint.set_drive_target(angle)
        velocities = [0.0] * 6 if qd is None else np.asarray(qd, dtype=np.float64).tolist()
        if hard or velocities != self._velocity_targets:  # (it changes at the setpoints' rate)
            for joint, velocity in zip(joints, velocities, strict=True):
                joint.set_drive_velocity_target(velocity)
            self._velocity_targets = velocities
        self.target_q = q

    def drive_target_arm(self, q: FloatArray, qd: FloatArray | None = None) -> None:
        """Set the target arm's joint drive targets (position and velocity feed-forward)."""
        self._set_target_joints(q, qd=qd)

    def place_target(self, q: FloatArray) -> None:
        """Put the target arm at `q` at rest (for set-up and tests)."""
        self._set_target_joints(q, hard=True)

    # --- the head ---------------------------------------------------------------------------

    def set_pan(self, pan_deg: float) -> None:
        """Set the pan angle (the motor model, not PhysX, moves the axis). The camera's pose
        follows from it directly; `sync_head` also turns the head's links in PhysX, which
        only SAPIEN's renderer shows (setting an articulation's joints each step is costly)."""
        self.pan_deg = pan_deg

    def sync_head(self) -> None:
        """Turn the head's pan joint in PhysX to the pan angle."""
        arms = self._arms
        arms.camera_q[arms.pan_index] = math.radians(self.pan_deg)
        arms.camera.set_qpos(arms.camera_q)
        arms.camera.set_qvel(np.zeros(arms.camera.dof))

    # --- stepping and reading -----------------------------------------------------------------

    @property
    def physics_due(self) -> bool:
        """Whether the next `step` steps PhysX (the time to set the target arm's drives)."""
        return self._ticks_in >= self.arm_ticks

    def step(self) -> None:
        """One tick: a PhysX step of `physics_dt_s` every `arm_ticks`-th."""
        self._target_pose = None
        if self._ticks_in < self.arm_ticks:
            self._ticks_in += 1
            return
        if self.arm_ticks > 1:
            pose = self._arms.target_link.entity_pose
            self._pose_then = (pose.p.tolist(), pose.q.tolist())
        target = self._arms.target
        target.set_qf(target.compute_passive_force(gravity=True, coriolis_and_centrifugal=True))
        self.scene.step()
        self._ticks_in = 1

    def camera_pose(self) -> FloatArray:
        """The camera frame at the lens's nodal point (x forward, y left, z up): the pan link
        at pan 0, turned by the pan angle about its (vertical) z axis."""
        return self.camera_pose_at(self.pan_deg)

    def camera_pose_at(self, pan_deg: float) -> FloatArray:
        """The camera frame (as `camera_pose`) with the head at `pan_deg`."""
        # (in plain floats: numpy's small-matrix calls cost four times the arithmetic)
        c, s = math.cos(math.radians(pan_deg)), math.sin(math.radians(pan_deg))
        (a0, a1, a2), (b0, b1, b2), (g0, g1, g2), (tx, ty) = self._pan_zero_rows
        x0, x1, x2 = a0 * c + a1 * s, b0 * c + b1 * s, g0 * c + g1 * s  # the new x axis
        nodal = self.layout.nodal_offset_m
        return np.array([[x0, a1 * c - a0 * s, a2, tx + x0 * nodal],
                         [x1, b1 * c - b0 * s, b2, ty + x1 * nodal],
                         [x2, g1 * c - g0 * s, g2, self.camera_height_m],
                         [0.0, 0.0, 0.0, 1.0]])

    def target_pose(self) -> FloatArray:
        """The target plate's centre and orientation (x right, y up, z toward the head)."""
        if self._target_pose is None:  # read once per step (the exposure and the truth)
            self._target_pose = target_pose_of(self.target_state())
        return self._target_pose

    def target_state(self) -> TargetState:
        """What the target's pose at this tick is made from (`target_pose_of` makes it):
        kept for each tick of an exposure, and made only for the ticks rendered."""
        now = self._arms.target_link.entity_pose
        if self._ticks_in >= self.arm_ticks or self._pose_then is None:
            return None, now, 1.0
        return self._pose_then, now, self._ticks_in / self.arm_ticks

    def target_entity(self) -> Any:
        """The plate link's SAPIEN entity (its visual, where a renderer exists)."""
        return self._arms.target_link.entity

    def target_arc(self) -> tuple[float, float]:
        """The plate centre's true arc angle (deg) and radius (m) about the pan axis."""
        p = self.target_pose()[:3, 3] - self.pan_axis_m
        return math.degrees(math.atan2(p[1], p[0])), math.hypot(p[0], p[1])


# The target's pose at a tick: (the pose at the start of its PhysX step as (position, wxyz
# quaternion) lists, or None at the step's end; the pose at the step's end; how far along).
TargetState = tuple[tuple[list[float], list[float]] | None, Any, float]


def target_pose_of(state: TargetState) -> FloatArray:
    """The target's pose (4x4) at the tick `state` was taken (FixationScene.target_state)."""
    then, now, fraction = state
    if then is None:
        return np.asarray(now.to_transformation_matrix())
    return _between(then, (now.p.tolist(), now.q.tolist()), fraction)


def _between(then: tuple[list[float], list[float]], now: tuple[list[float], list[float]],
             fraction: float) -> FloatArray:
    """The pose `fraction` of the way from `then` to `now` (positions, wxyz quaternions):
    position linearly, rotation by normalized lerp (within one PhysX step the plate turns
    well under a degree, where it differs from slerp by ~1e-7 of the angle). Plain floats:
    this runs at every tick."""
    (p0, q0), (p1, q1) = then, now
    x, y, z = (a + fraction * (b - a) for a, b in zip(p0, p1, strict=True))
    if sum(a * b for a, b in zip(q0, q1, strict=True)) < 0.0:  # the nearer of q1 and -q1
        q1 = [-b for b in q1]
    w, i, j, k = (a + fraction * (b - a) for a, b in zip(q0, q1, strict=True))
    scale = 2.0 / (w * w + i * i + j * j + k * k)  # (normalizes the quaternion)
    return np.array([
        [1.0 - scale * (j * j + k * k), scale * (i * j - w * k), scale * (i * k + w * j), x],
        [scale * (i * j + w * k), 1.0 - scale * (i * i + k * k), scale * (j * k - w * i), y],
        [scale * (i * k - w * j), scale * (j * k + w * i), 1.0 - scale * (i * i + j * j), z],
        [0.0, 0.0, 0.0, 1.0]])


def _rot_z(angle_rad: float) -> FloatArray:
    c, s = math.cos(angle_rad), math.sin(angle_rad)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
