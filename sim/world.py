"""The simulated world: the scene, the pan motor and the camera, stepped at 565 Hz (the
target arm's PhysX every `world.arm_physics_ticks`-th tick: sim/scene.py).

`SimWorld` is the core the world service runs (and the virtual-time runner will): it never
reads a clock; its time is the count of physics steps. It implements protocol.backend.SteppedBackend
(the world service's whole view of a world).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import overload

import numpy as np

from protocol.backend import ArcGoal, CommandRefused, Exposure, Field, FloatArray, StepResult
from protocol.config import WorldConfig
from protocol.messages import Optics
from sim.camera import Intrinsics, intrinsics
from sim.motor import MotorParams, PanMotor
from sim.puma560 import JOINT_ACCEL_LIMITS_DPS2, JOINT_SPEED_LIMITS_DPS
from sim.render import ProjectionRenderer, Renderer, SensorNoise, expose, load_texture
from sim.scene import (
    PHYSICS_RATE_HZ,
    FixationScene,
    ReachError,
    SceneLayout,
    TargetState,
    target_pose_of,
)

EXTRAPOLATE_S = 0.02  # 5 setpoints of a 250 Hz stream
# Each joint's arc setpoints may step from where its drive is now, and change its velocity
# from the last setpoint's, by what its speed (acceleration) limit allows over the time since
# the last accepted setpoint (on the runner's clock), with a burst of at most this much of it:
# a budget per joint, refilled at the limit and spent by each accepted setpoint, so that a
# stream cannot go beyond the limit by more than the burst however long it lasts. The
# drives' PD response takes ~50 ms (damping / stiffness), so a burst this size moves no joint
# faster than its limit; it also covers a 250 Hz stream arriving bunched by up to the world
# loop's own catch-up bound (50 ms).
ARC_SLACK_S = 0.05
# A stream the world fell behind on (a stall, a loaded machine) has the time since its last
# accepted setpoint, up to this, at its joints' limits on top of the burst: it is taken up
# again, and the drive's slew limit moves the arm there within its rates. Beyond it the
# stream is taken as new (the budgets full), and must start where the arm is.
ARC_CATCH_UP_S = 5.0
MAX_ARC_DEG = 180.0
MAX_ARC_VELOCITY_DPS = 1000.0  # beyond this a setpoint's velocity is absurd, whatever the arm
VELOCITY_TOLERANCE = 1.02  # the setpoint's joint velocities may exceed the limits by 2 %
SATURATION_QUIET_S = 0.1  # a saturation has ended when no limit held the pan for this long
# Following a target that moves at its velocity feed-forward, the target arm ends a PhysX
# step of h this far behind the drive target it had for the step, times h: PhysX's TGS
# solver applies the drive over its 10 position iterations, (10 + 1) / (2 x 10) = 0.55 of
# the way; measured 0.555-0.575 on the Puma's joints at 1 to 12 ticks a step.
DRIVE_LAG_FRACTION = 0.565


class ExposureSamples(Sequence[tuple[FloatArray, FloatArray]]):
    """An exposure's (camera pose, target pose) at each of its ticks, each made when first
    read: a field renders a few of its ~9 sub-steps (sim.render.blur_samples), and making
    the poses of all of them cost more than rendering."""

    def __init__(self, scene: FixationScene, ticks: list[tuple[float, TargetState]]) -> None:
        self._scene, self._ticks = scene, ticks
        self._made: dict[int, tuple[FloatArray, FloatArray]] = {}

    def __len__(self) -> int:
        return len(self._ticks)

    @overload
    def __getitem__(self, index: int) -> tuple[FloatArray, FloatArray]: ...
    @overload
    def __getitem__(self, index: slice) -> list[tuple[FloatArray, FloatArray]]: ...

    def __getitem__(self, index: int | slice
                    ) -> tuple[FloatArray, FloatArray] | list[tuple[FloatArray, FloatArray]]:
        if isinstance(index, slice):
            return [self[i] for i in range(*index.indices(len(self)))]
        if index < 0:
            index += len(self._ticks)
        made = self._made.get(index)
        if made is None:
            pan_deg, target = self._ticks[index]  # (IndexError past the end, as a list)
            made = self._made[index] = (self._scene.camera_pose_at(pan_deg),
                                        target_pose_of(target))
        return made


class SimWorld:
    """Backend of the simulated lab. Commands are validated when given; `step` advances
    the world by one 1/565 s tick."""

    def __init__(self, settings: WorldConfig | None = None, optics: Optics | None = None, *,
                 renderer_factory: Callable[[FixationScene], Renderer] | None = None,
                 render_system: object = None) -> None:
        self.settings = s = settings or WorldConfig()
        self.optics = optics or Optics()
        self.scene = FixationScene(SceneLayout(nodal_offset_m=s.nodal_offset_m),
                                   rate_hz=PHYSICS_RATE_HZ, arm_ticks=s.arm_physics_ticks,
                                   render_system=render_system)
        self._render_system = render_system
        self.dt_s = self.scene.dt_s
        self.renderer: Renderer = (
            renderer_factory(self.scene) if renderer_factory
            else ProjectionRenderer(load_texture(), self.scene.layout.plate_size_m))
        self.motor = PanMotor(MotorParams(
            T_A_s=s.T_A_s, K_A=s.K_A, pan_limit_deg=s.pan_limit_deg,
            max_velocity_dps=s.pan_max_velocity_dps,
            max_acceleration_dps2=s.pan_max_acceleration_dps2))
        # The saturation in progress: its start, its steps at each limit, and the last
        # step a limit held (it ends after SATURATION_QUIET_S without one).
        self._saturation: tuple[float, int, int, float] | None = None
        self.noise = SensorNoise(np.random.default_rng(s.seed), self.optics.height_px,
                                 self.optics.width_px)
        self.tick = 0
        self.focal_mm = self._focal_goal_mm = self._checked_focal(s.focal_mm)
        self._k = intrinsics(self.optics, self.focal_mm)
        self._zoom_log_per_field = (math.log(self.optics.focal_max_mm / self.optics.focal_min_mm)
                                    / s.zoom_range_s / s.field_rate_hz)
        self._increment_deg = 0.0
        self._last_command_s = -math.inf
        self._dead_man = True
        self._field_period_s = 1.0 / s.field_rate_hz
        self._exposure_s = min(s.exposure_s, self._field_period_s)
        self._field_index = 0
        self._samples: list[tuple[float, TargetState]] = []  # (pan_deg, target) a tick
        self._arc_q = self.scene.solve_arc(0.0, s.radius_m)
        self.scene.place_target(self._arc_q)
        self._arc_qd = np.zeros(6)
        # The joints' rate per degree of arc here, until setpoints give their own (so that a
        # first setpoint's velocity is checked against the arm's real rates).
        self._dq_per_deg = (self.scene.solve_arc(0.5, s.radius_m, initial_q=self._arc_q)
                            - self._arc_q) / 0.5
        self._arc_deg, self._arc_radius_m = 0.0, s.radius_m
        self.arm_limit_scale = s.arm_limit_scale
        self._speed_rad_s = np.radians(JOINT_SPEED_LIMITS_DPS) * s.arm_limit_scale
        self._accel_rad_s2 = np.radians(JOINT_ACCEL_LIMITS_DPS2) * s.arm_limit_scale**2
        self._arc_set_s = 0.0
        # The arc setpoints' budgets (check_arc_rates): each joint's step (rad), then each
        # one's velocity change (rad/s), in one array (one numpy operation for both, at
        # 250 Hz); and what a setpoint that passed the check would leave of them.
        self._arc_budget = np.concatenate((self._speed_rad_s, self._accel_rad_s2)) * ARC_SLACK_S
        self._arc_checked: tuple[ArcGoal, FloatArray] | None = None
        self._q_drive = self._arc_q.copy()  # where the target arm's drives are sent now
        self._pending_field: Field | None = None

    @property
    def time_s(self) -> float:
        return self.tick * self.dt_s

    @property
    def intrinsics(self) -> Intrinsics:
        return self._k

    # --- commands (Backend) ---------------------------------------------------------------

    def set_pan_command(self, increment_deg: float) -> None:
        limit = self.settings.max_pan_speed_dps / self.settings.K_A
        if not math.isfinite(increment_deg) or abs(increment_deg) > limit:
            raise CommandRefused(f"pan command {increment_deg!r} deg refused: need a finite "
                                 f"increment within +-{limit:.4g} deg (+-"
                                 f"{self.settings.max_pan_speed_dps:g} deg/s)")
        self._increment_deg = increment_deg
        self._last_command_s = self.time_s

    def set_zoom(self, focal_mm: float) -> None:
        """Drive the zoom to `focal_mm`: the lens moves there at its speed (zoom_range_s
        for its whole range, at a constant rate of the focal length's logarithm: a zoom
        motor turns the cam at one speed), one step per field."""
        self._focal_goal_mm = self._checked_focal(focal_mm)

    def _move_zoom(self) -> None:
        """The lens's move over one field period toward its goal."""
        goal, now = self._focal_goal_mm, self.focal_mm
        if goal == now:
            return
        step = self._zoom_log_per_field
        moved = now * math.exp(math.copysign(step, goal - now))
        self.focal_mm = goal if abs(math.log(goal / now)) <= step else moved
        self._k = intrinsics(self.optics, self.focal_mm)

    def set_target_arc(self, arc_deg: float, radius_m: float, velocity_dps: float = 0.0
                       ) -> None:
        """Drive the target arm to an arc point (the plant's own interface, for set-up and
        tests: the world service checks each setpoint with `check_arc_rates` first)."""
        self.drive_arc(self.arc_goal(arc_deg, radius_m, velocity_dps))

    def arc_goal(self, arc_deg: float, radius_m: float, velocity_dps: float = 0.0) -> ArcGoal:
        """An arc setpoint solved to joints; CommandRefused if it is not a number, absurd or
        out of the arm's reach."""
        values = (arc_deg, radius_m, velocity_dps)
        if not all(math.isfinite(v) for v in values) or radius_m <= 0:
            raise CommandRefused(f"arc setpoint ({arc_deg!r} deg, {radius_m!r} m, "
                                 f"{velocity_dps!r} deg/s) refused: need finite numbers and a "
                                 "positive radius")
        if abs(arc_deg) > MAX_ARC_DEG or abs(velocity_dps) > MAX_ARC_VELOCITY_DPS:
            raise CommandRefused(f"arc setpoint ({arc_deg:.6g} deg, {velocity_dps:.6g} deg/s) "
                                 f"refused: need |arc| <= {MAX_ARC_DEG:g} deg and |velocity| "
                                 f"<= {MAX_ARC_VELOCITY_DPS:g} deg/s")
        try:
            q = self.scene.solve_arc(arc_deg, radius_m, initial_q=self._arc_q)
        except ReachError as exc:
            raise CommandRefused(str(exc)) from None
        # Joint velocities to feed forward: the joints' rate per degree of arc (from this
        # setpoint and the one before) times the arc velocity the robot asks for. Taken from
        # the arc, not from when setpoints arrive, so a late or bunched stream does not upset it.
        dq_per_deg = self._dq_per_deg
        step_deg = arc_deg - self._arc_deg
        if abs(step_deg) > 1e-9 and abs(radius_m - self._arc_radius_m) < 1e-9:
            dq_per_deg = (q - self._arc_q) / step_deg
        return ArcGoal(arc_deg, radius_m, velocity_dps, q, dq_per_deg * velocity_dps,
                       dq_per_deg)

    def drive_target(self, at_s: float | None = None) -> tuple[FloatArray, FloatArray]:
        """The target arm's drive target now (or at `at_s`, from the setpoints so far): joint
        angles (rad) and velocities (rad/s)."""
        elapsed_s = (self.time_s if at_s is None else at_s) - self._arc_set_s
        moving = elapsed_s <= EXTRAPOLATE_S
        return (self._arc_q + self._arc_qd * min(elapsed_s, EXTRAPOLATE_S),
                self._arc_qd if moving else np.zeros(6))

    def check_arc_rates(self, goal: ArcGoal, since_accepted_s: float = 0.0) -> None:
        """CommandRefused if the setpoint asks a joint for more than the arm's limits
        (sim/puma560.py, times arm_limit_scale): a velocity beyond its speed limit, or a step
        from where the drive is now (its velocity change from the last setpoint's) beyond the
        joint's budget: its speed (acceleration) limit times `since_accepted_s` (the runner's
        time since the last setpoint it accepted) on top of what the setpoints before left
        of an ARC_SLACK_S burst, and at most the burst plus `since_accepted_s` (beyond
        ARC_CATCH_UP_S: the burst alone). A setpoint that passes spends the budgets when it
        is driven (drive_arc)."""
        q_now, _ = self.drive_target()
        qd_now = self._arc_qd  # the last setpoint's (a stream held back stops the drive)
        asked = np.abs(np.concatenate((goal.q - q_now, goal.qd - qd_now)))
        # (the limits read at each setpoint, as the drives' slew reads them: an arm whose
        # limits change after the world is built is checked at the new ones)
        rates = np.concatenate((self._speed_rad_s, self._accel_rad_s2))
        burst = rates * ARC_SLACK_S
        if since_accepted_s > ARC_CATCH_UP_S:
            allowed = burst
        else:  # what is left, refilled since at the limits: at most the burst plus that
            allowed = (np.minimum(burst, self._arc_budget)
                       + rates * max(0.0, since_accepted_s))
        velocity, speed_allowed = np.abs(goal.qd), self._speed_rad_s * VELOCITY_TOLERANCE
        if (velocity > speed_allowed).any():  # (the message only then: this runs at 250 Hz)
            joint = int((velocity / speed_allowed).argmax())
            raise CommandRefused(
                f"{self._refused_arc(goal, joint)} a velocity of "
                f"{math.degrees(abs(goal.qd[joint])):.4g} deg/s, beyond its speed limit "
                f"{math.degrees(self._speed_rad_s[joint]):.4g} deg/s ({goal.velocity_dps:.6g} "
                "deg/s of arc asked)")
        if (asked > allowed).any():  # (a budget spent to the last bit is 0: no ratio)
            i = int((asked - allowed).argmax() if (allowed <= 0).any() else
                    (asked / allowed).argmax())
            joint, step = i % 6, i < 6
            what, unit, limit = (("a step of", "deg", "speed") if step
                                 else ("a velocity change of", "deg/s", "acceleration"))
            raise CommandRefused(
                f"{self._refused_arc(goal, joint)} {what} {math.degrees(asked[i]):.4g} {unit}, "
                f"beyond the {math.degrees(allowed[i]):.4g} {unit} its {limit} limit allows it "
                f"now (with at most a {ARC_SLACK_S * 1e3:.0f} ms burst beyond the limit)")
        self._arc_checked = (goal, allowed - asked)

    @staticmethod
    def _refused_arc(goal: ArcGoal, joint: int) -> str:
        return (f"arc setpoint {goal.arc_deg:.6g} deg at {goal.radius_m:.6g} m refused: joint "
                f"{joint + 1} would need")

    def drive_arc(self, goal: ArcGoal) -> None:
        """Hold the target arm's drives on a solved setpoint, moving on at its velocity
        (one that check_arc_rates passed spends the joints' budgets)."""
        checked = self._arc_checked
        if checked is not None and checked[0] is goal:
            self._arc_budget = checked[1]
        self._arc_checked = None
        self._dq_per_deg = goal.dq_per_deg
        self._arc_qd = goal.qd
        self._arc_q, self._arc_deg, self._arc_radius_m = goal.q, goal.arc_deg, goal.radius_m
        self._arc_set_s = self.time_s

    def hold_pan(self) -> None:
        """Command the pan motor to zero velocity (the world refuses the commands it gets)."""
        self._increment_deg = 0.0

    def read_encoder(self) -> float:
        return self.motor.pan_deg

    def grab_field(self) -> Field | None:
        field, self._pending_field = self._pending_field, None
        return field

    def _checked_focal(self, focal_mm: float) -> float:
        problem = self.optics.lens_problem(focal_mm)
        if problem is not None:
            raise CommandRefused(f"zoom refused: {problem}")
        return focal_mm

    # --- stepping ---------------------------------------------------------------------------

    def _saturation_events(self, s: WorldConfig) -> list[tuple[str, str]]:
        """The motor's saturation as events: when it starts, and when it has ended (no limit
        held the pan for SATURATION_QUIET_S: an acceleration limit that holds a few steps
        after each new visual error is one saturation, not one per field)."""
        velocity, acceleration = self.motor.velocity_limited, self.motor.acceleration_limited
        now, events = self.time_s, []
        if velocity or acceleration:
            if self._saturation is None:
                held = " and ".join(n for n, h in (("velocity", velocity),
                                                   ("acceleration", acceleration)) if h)
                events.append(("motor_saturated", f"pan motor at its {held} limit (at most "
                               f"{s.pan_max_velocity_dps:g} deg/s, "
                               f"{s.pan_max_acceleration_dps2:g} deg/s^2)"))
                self._saturation = (now, 0, 0, now)
            began, v_steps, a_steps, _ = self._saturation
            self._saturation = (began, v_steps + velocity, a_steps + acceleration, now)
        elif self._saturation is not None and now - self._saturation[3] > SATURATION_QUIET_S:
            began, v_steps, a_steps, last = self._saturation
            events.append(("motor_unsaturated", f"pan motor within its limits again after "
                           f"{(last - began) * 1e3:.0f} ms ({v_steps} steps at the velocity "
                           f"limit, {a_steps} at the acceleration limit)"))
            self._saturation = None
        return events

    def step(self, *, render_inline: bool = True) -> StepResult:
        """Advance one physics step. An exposure that ends in this step is returned; with
        `render_inline` it is also rendered now and kept for `grab_field`."""
        s = self.settings
        result = StepResult(time_s=0.0, pan_deg=0.0)
        if not self._dead_man and self.time_s - self._last_command_s > s.dead_man_s:
            self._dead_man = True
            self._increment_deg = 0.0
            result.events.append(("dead_man", f"no pan command for {s.dead_man_s * 1000:.0f} ms:"
                                              " pan motor commanded to zero velocity"))
        elif self._dead_man and self.time_s - self._last_command_s <= s.dead_man_s:
            self._dead_man = False
            result.events.append(("resumed", "pan commands arriving again"))
        was_at_stop = self.motor.at_stop
        self.motor.step(self._increment_deg, self.dt_s)
        if self.motor.at_stop and not was_at_stop:
            result.events.append(("pan_stop", f"pan axis at its stop ({self.motor.pan_deg:g} deg)"))
        result.pan_saturated = self.motor.velocity_limited or self.motor.acceleration_limited
        if result.pan_saturated or self._saturation is not None:  # (the physics' hot path)
            result.events.extend(self._saturation_events(s))
        self.scene.set_pan(self.motor.pan_deg)
        if self._render_system is not None:
            self.scene.sync_head()
        if self.scene.physics_due:
            self._drive_arm()
        self.scene.step()
        self.tick += 1
        now = self.time_s
        result.time_s, result.pan_deg = now, self.motor.pan_deg
        start = self._field_index * self._field_period_s
        if start <= now <= start + self._exposure_s:
            self._samples.append((self.motor.pan_deg, self.scene.target_state()))
        elif now > start + self._exposure_s:
            if self._samples:
                result.exposure = Exposure(self._field_index, start, start + self._exposure_s,
                                           self.focal_mm, ExposureSamples(self.scene,
                                                                          self._samples))
                if render_inline:
                    self._pending_field = self.render(result.exposure)
            self._samples = []
            self._field_index += 1
            self._move_zoom()  # (between exposures: each field at one focal length)
        return result

    def _drive_arm(self) -> None:
        """Set the target arm's drives for the PhysX step that starts now, from the
        setpoints so far: to where they would be DRIVE_LAG_FRACTION of the way to its last
        tick, which leaves the arm where it is at one tick a step (today's 565 Hz arm) at
        the step's end, whatever the step's length."""
        step_s = self.scene.physics_dt_s
        # (+0.0 at one tick a step: the tick's own target, as before)
        at_s = self.time_s + (self.scene.arm_ticks - 1) * DRIVE_LAG_FRACTION * self.dt_s
        # Move on from the newest setpoint at its velocity until the next one comes (for at
        # most EXTRAPOLATE_S: a stream that stops leaves the arm where it was sent).
        moving = at_s - self._arc_set_s <= EXTRAPOLATE_S
        q_drive, qd_drive = self.drive_target(at_s)
        # The drives slew at most at the joints' speed limits, whatever they were sent (a
        # stream taken up again after a stall catches up within the arm's rates).
        reach = self._speed_rad_s * step_s
        # (np.minimum/np.maximum: np.clip's Python wrapper cost more than the clipping)
        q_slewed = self._q_drive + np.minimum(np.maximum(q_drive - self._q_drive, -reach), reach)
        if not (q_slewed == q_drive).all():  # (np.array_equal, without its checks' cost)
            qd_drive, moving = (q_slewed - self._q_drive) / step_s, True
        self._q_drive = q_slewed
        self.scene.drive_target_arm(q_slewed, qd_drive if moving else None)

    def render(self, exposure: Exposure) -> Field:
        """The field an exposure produced (thread-safe apart from the noise generator, which
        only the one render thread uses)."""
        k = intrinsics(self.optics, exposure.focal_mm)
        image = expose(self.renderer, exposure.samples, k, noise_dn=self.settings.noise_dn,
                       noise=self.noise)
        return Field(image=image, exposure_start_s=exposure.start_s,
                     exposure_end_s=exposure.end_s, focal_mm=exposure.focal_mm,
                     sub_steps=len(exposure.samples))

    def details(self) -> dict[str, float]:
        """What the world says of itself beside its configuration (config/world, in both
        engines): its tick and its target arm's PhysX rate, and the focal length now."""
        return {"physics_rate_hz": 1 / self.dt_s,
                "arm_physics_rate_hz": 1 / self.scene.physics_dt_s, "focal_mm": self.focal_mm}

    def truth(self) -> tuple[float, float, float]:
        """True target angle (deg), its radius (m), and the pan angle (deg)."""
        arc_deg, radius_m = self.scene.target_arc()
        return arc_deg, radius_m, self.motor.pan_deg
