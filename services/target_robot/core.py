"""The target robot's pure core: the paper's two motion classes, and motions whose
parameters change during the run, as arc trajectories.

Every control cycle ruckig (online, jerk-limited trajectory generation) moves the arc
setpoint toward its target. A sinusoid follows the reference -A cos(w t) (position,
velocity and acceleration, so it is followed without lag), which starts and ends at rest
at -A; a constant-velocity run goes to the far end of the arc at a velocity limit of v, and
back. The changing motions are the same two mechanisms with a changing reference (see
`reference`): amplitude steps and a frequency chirp (references of the -A cos form), a
seeded manoeuvre (a faded sum of sinusoids), and ramps at a new velocity on each leg of
the arc. Around these the robot moves to the radius and the start, settles, and goes back
to 0 after the motion. A motion is checked before it starts: the reference's own velocity,
acceleration and jerk against the arm's arc limits, then the same generator run dry and
mapped to the arm's joints through its kinematics: one that would exceed a joint's
velocity or acceleration is refused with the figure and by how much, never clipped.
"""

from __future__ import annotations

import json
import math
import random
from collections.abc import Callable, Iterator, Mapping
from contextlib import AbstractContextManager, nullcontext
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
import numpy.typing as npt
from ruckig import (
    ControlInterface,
    InputParameter,
    OutputParameter,
    Result,
    Ruckig,
    RuckigError,
    Trajectory,
)

from protocol.keys import Keys
from protocol.messages import ArcSetpoint, MotionPlan, MotionStatus, TargetPose
from services.bus import Bus, Sequences
from services.params import QueryError, choice, only, whole
from services.params import number as query_number
from sim.puma560 import JOINT_ACCEL_LIMITS_DPS2, JOINT_JERK_LIMITS_DPS3, JOINT_SPEED_LIMITS_DPS

FloatArray = npt.NDArray[np.float64]
CONTROL_RATE_HZ = 250.0
POSE_LOG_RATE_HZ = 50.0
SINUSOID_RADIUS_M = 1.34  # the paper's radii (sections 4 and 5.3)
RAMP_RADIUS_M = 1.37
# Moves that are not the experiment (to the start, and back to 0) use this share of the limits.
POSITIONING_SHARE = 0.5
# ... and no faster than this: slow enough for the camera to keep the whole target plate in
# the field at the longest focal length of the paper's runs. At 100.8 mm the plate fills
# 265 of the 640 pixels, so the matcher loses it beyond 1.06 deg of visual error; 4 deg/s
# leaves 0.37 deg of steady error (v T / K) and room for the start's overshoot.
POSITIONING_MAX_DPS = 4.0
POSITIONING_MAX_DPS2 = 20.0
SETTLE_S = 1.0  # rest at the start before the experiment motion, so the camera settles
# The radius changes (1.34 m for sinusoids, 1.37 m for ramps) before the arc motion starts.
RADIUS_LIMITS = (0.05, 0.2, 2.0)  # m/s, m/s^2, m/s^3
# A manoeuvre: this many sinusoids, their frequencies drawn from this band (Hz), faded in
# from rest and out to rest over this long (or a quarter of the motion, if shorter).
MANOEUVRE_COMPONENTS = 3
MANOEUVRE_BAND_HZ = (0.2, 1.5)
MANOEUVRE_FADE_S = 1.5
MOST_VALUES = 20  # the longest list of amplitudes or velocities a motion takes
# How far past the rate grid's ends the arm's reach is looked for, and in what steps (the
# Puma reaches ~22.3 deg of arc at 1.34 m: a motion past it had its setpoints refused by
# the world mid-run, the arm held, then snapped back when they came into reach).
REACH_SEARCH_DEG = 45.0
REACH_STEP_DEG = 0.1
# Which arc velocity, acceleration, jerk a refusal suggests lowering, per kind.
_LOWER = {"sinusoid": "amplitude or frequency", "steps": "amplitudes or frequency",
          "chirp": "amplitude or the higher frequency", "manoeuvre": "amplitude",
          "ramp": "velocity", "ramps": "velocities"}


class MotionRefused(QueryError):
    """A motion request that is malformed, or that the arm cannot carry out."""


@dataclass(frozen=True, slots=True, kw_only=True)
class MotionSpec:
    kind: str  # "sinusoid", "ramp", "steps", "chirp", "ramps" or "manoeuvre"
    radius_m: float
    amplitude_deg: float = 0.0  # sinusoid, chirp, manoeuvre (its peak)
    period_s: float = 0.0  # sinusoid, steps
    cycles: int = 4  # sinusoid; steps: per amplitude
    velocity_dps: float = 0.0  # ramp
    arc_deg: float = 20.0  # ramp, ramps
    amplitudes_deg: tuple[float, ...] = ()  # steps
    velocities_dps: tuple[float, ...] = ()  # ramps: one leg of the arc each
    f0_hz: float = 0.0  # chirp: from f0 to f1
    f1_hz: float = 0.0
    duration_s: float = 0.0  # chirp, manoeuvre: the motion's length
    seed: int = 0  # manoeuvre


@dataclass(frozen=True, slots=True)
class Setpoint:
    arc_deg: float
    velocity_dps: float
    acceleration_dps2: float
    phase: str  # "to_radius", "to_start", "settle", "motion", "stop", "return", "brake"
    radius_m: float = 0.0


States = tuple[FloatArray, FloatArray, FloatArray]


@dataclass(frozen=True, slots=True)
class Reference:
    """What ruckig follows during the motion: position, velocity and acceleration (deg,
    deg/s, deg/s^2) at times from the motion's start, for `duration_s`. It begins at rest
    (or at a turning point) at `start_deg`, never leaves +-`span_deg`, and ends at
    `end_deg` (from where the robot comes to rest)."""

    duration_s: float
    start_deg: float
    end_deg: float
    span_deg: float
    states: Callable[[FloatArray], States]


def _smoothstep(u: FloatArray) -> States:
    """The quintic 0-to-1 step over u in [0, 1] (held outside), with its first and second
    derivatives in u: position, velocity and acceleration stay continuous through it."""
    u = np.clip(u, 0.0, 1.0)
    return (u**3 * (10 - 15 * u + 6 * u**2), 30 * u**2 * (1 - u) ** 2,
            60 * u * (1 - u) * (1 - 2 * u))


def _cosine(amplitude: FloatArray, d_amplitude: FloatArray, dd_amplitude: FloatArray,
            phase: FloatArray, d_phase: FloatArray | float, dd_phase: FloatArray | float
            ) -> States:
    """-a(t) cos(phi(t)) and its first two derivatives (the product and chain rules)."""
    c, s = np.cos(phase), np.sin(phase)
    position = -amplitude * c
    velocity = -d_amplitude * c + amplitude * s * d_phase
    acceleration = (-dd_amplitude * c + 2 * d_amplitude * s * d_phase
                    + amplitude * (c * d_phase**2 + s * dd_phase))
    return position, velocity, acceleration


def step_amplitudes(spec: MotionSpec) -> Reference:
    """Amplitude steps: -a(t) cos(w t) at one period, `cycles` whole cycles at each
    amplitude in turn. The amplitude changes smoothly over one cycle between them (a
    quintic step), so position, velocity and acceleration stay continuous; the motion
    starts and ends at rest at -a like a sinusoid."""
    amps = np.array(spec.amplitudes_deg)
    period, hold = spec.period_s, spec.cycles
    w = 2 * math.pi / period
    block = hold + 1  # cycles per amplitude: held, then the change to the next

    def states(t: FloatArray) -> States:
        k = t / period
        i = np.minimum((k // block).astype(int), len(amps) - 1)
        nxt = np.minimum(i + 1, len(amps) - 1)
        u = np.where(i == len(amps) - 1, 0.0, k - i * block - hold)
        s, ds, dds = _smoothstep(u)
        jump = amps[nxt] - amps[i]
        return _cosine(amps[i] + jump * s, jump * ds / period, jump * dds / period**2,
                       w * t, w, 0.0)

    return Reference(duration_s=(len(amps) * block - 1) * period, start_deg=-float(amps[0]),
                     end_deg=-float(amps[-1]), span_deg=float(np.max(amps)), states=states)


def chirp_cycles(spec: MotionSpec) -> int:
    """The whole cycles a chirp makes: its length is rounded to them, so that it ends at
    rest at -A like a sinusoid (the phase, integrated, is then a multiple of 2 pi)."""
    return max(1, round((spec.f0_hz + spec.f1_hz) / 2 * spec.duration_s))


def chirp(spec: MotionSpec) -> Reference:
    """A linear frequency chirp -A cos(phi(t)), the frequency going from f0 to f1: phi is
    the integrated frequency 2 pi (f0 t + (f1 - f0) t^2 / 2D), with analytic velocity and
    acceleration; D is `duration_s` rounded to whole cycles (chirp_cycles)."""
    f0, f1 = spec.f0_hz, spec.f1_hz
    length = chirp_cycles(spec) / ((f0 + f1) / 2)
    rate = (f1 - f0) / length  # Hz per s
    a = spec.amplitude_deg

    def states(t: FloatArray) -> States:
        phase = 2 * math.pi * (f0 * t + rate * t**2 / 2)
        ones = np.ones_like(t)
        return _cosine(a * ones, 0 * ones, 0 * ones, phase, 2 * math.pi * (f0 + rate * t),
                       2 * math.pi * rate)

    return Reference(duration_s=length, start_deg=-a, end_deg=-a, span_deg=a, states=states)


def manoeuvre_components(seed: int) -> list[tuple[float, float, float]]:
    """A manoeuvre's sinusoids as (frequency Hz, phase rad, weight), the weights summing to
    1: drawn from Python's seeded generator, whose stream is stable across versions (same
    seed, same trajectory). Weights fall as 1/f, so each carries a like share of velocity."""
    draw = random.Random(seed)
    low, high = MANOEUVRE_BAND_HZ
    parts = [(draw.uniform(low, high), draw.uniform(0, 2 * math.pi), draw.uniform(0.5, 1.0))
             for _ in range(MANOEUVRE_COMPONENTS)]
    total = sum(share / f for f, _, share in parts)
    return [(f, phase, share / f / total) for f, phase, share in parts]


def manoeuvre(spec: MotionSpec) -> Reference:
    """A random-but-seeded manoeuvring target: e(t) sum_k A c_k sin(w_k t + p_k), the
    envelope e fading it in from rest and out to rest at 0 (quintic steps over
    MANOEUVRE_FADE_S, or a quarter of the motion). Never beyond +-A: the weights sum to 1."""
    parts = manoeuvre_components(spec.seed)
    length, a = spec.duration_s, spec.amplitude_deg
    fade = min(MANOEUVRE_FADE_S, length / 4)

    def states(t: FloatArray) -> States:
        x = v = acc = np.zeros_like(t)
        for f, phase, weight in parts:
            w = 2 * math.pi * f
            s, c = np.sin(w * t + phase), np.cos(w * t + phase)
            x, v, acc = x + a * weight * s, v + a * weight * w * c, acc - a * weight * w * w * s
        rise, d_rise, dd_rise = _smoothstep(t / fade)
        fall, d_fall, dd_fall = _smoothstep((length - t) / fade)
        e = rise * fall
        de = (d_rise * fall - rise * d_fall) / fade
        dde = (dd_rise * fall - 2 * d_rise * d_fall + rise * dd_fall) / fade**2
        return e * x, de * x + e * v, dde * x + 2 * de * v + e * acc

    return Reference(duration_s=length, start_deg=0.0, end_deg=0.0, span_deg=a, states=states)


def sinusoid(spec: MotionSpec) -> Reference:
    """The paper's sinusoid -A cos(w t), `cycles` whole periods."""
    w, a = 2 * math.pi / spec.period_s, spec.amplitude_deg

    def states(t: FloatArray) -> States:
        ones = np.ones_like(t)
        return _cosine(a * ones, 0 * ones, 0 * ones, w * t, w, 0.0)

    return Reference(duration_s=spec.cycles * spec.period_s, start_deg=-a, end_deg=-a,
                     span_deg=a, states=states)


_REFERENCES: dict[str, Callable[[MotionSpec], Reference]] = {
    "sinusoid": sinusoid, "steps": step_amplitudes, "chirp": chirp, "manoeuvre": manoeuvre}


def reference(spec: MotionSpec) -> Reference | None:
    """The reference a motion follows (None for ramps: those move leg by leg, `legs`)."""
    make = _REFERENCES.get(spec.kind)
    return make(spec) if make is not None else None


def legs(spec: MotionSpec) -> tuple[float, ...]:
    """A ramp's (or ramps') velocity on each leg of the arc, forward then back in turn."""
    return (spec.velocity_dps,) * 2 if spec.kind == "ramp" else spec.velocities_dps


def _reference_times(duration_s: float, dt_s: float, chunk: int = 2048) -> Iterator[FloatArray]:
    """The control cycles' times 1 dt, 2 dt, ... through the motion, a chunk at a time."""
    steps = round(duration_s / dt_s)
    for first in range(1, steps + 1, chunk):
        yield np.arange(first, min(first + chunk, steps + 1), dtype=np.float64) * dt_s


def reference_needs(ref: Reference, dt_s: float) -> tuple[float, float, float]:
    """The largest arc velocity, acceleration and jerk the reference asks for at the
    control cycles (the jerk from one cycle's change of its acceleration)."""
    peak_v = peak_a = peak_j = 0.0
    previous: float | None = None
    for t in _reference_times(ref.duration_s, dt_s):
        _, v, a = ref.states(np.concatenate([[0.0], t]) if previous is None else t)
        joined = a if previous is None else np.concatenate([[previous], a])
        peak_v = max(peak_v, float(np.max(np.abs(v))))
        peak_a = max(peak_a, float(np.max(np.abs(a))))
        if joined.size > 1:
            peak_j = max(peak_j, float(np.max(np.abs(np.diff(joined)))) / dt_s)
        previous = float(a[-1])
    return peak_v, peak_a, peak_j


class ArmKinematics:
    """How fast each joint turns per degree of arc, over the arc (from the arm's inverse
    kinematics): dq_i/dtheta and d2q_i/dtheta2 on a grid; and how far along the arc the arm
    reaches (`reach_deg`, low and high ends)."""

    def __init__(self, solve: Callable[[float, FloatArray | None], FloatArray],
                 radius_m: float, extent_deg: float = 20.0, step_deg: float = 0.5, *,
                 limit_scale: float = 1.0) -> None:
        self.radius_m = radius_m
        # The joints' limits times this (1: the Puma's, sim/puma560.py; more only for an
        # idealized arm, e.g. to drive the camera past its bounds in a validation sweep).
        self.limit_scale = limit_scale
        self.speed_limits_dps = np.array(JOINT_SPEED_LIMITS_DPS) * limit_scale
        self.accel_limits_dps2 = np.array(JOINT_ACCEL_LIMITS_DPS2) * limit_scale**2
        self.jerk_limits_dps3 = np.array(JOINT_JERK_LIMITS_DPS3) * limit_scale**3
        self.grid_deg = np.arange(-extent_deg, extent_deg + step_deg / 2, step_deg)
        q = np.empty((len(self.grid_deg), 6))
        middle = len(self.grid_deg) // 2
        q[middle] = solve(0.0, None)
        for direction in (1, -1):  # continue from the middle so the branch never flips
            i = middle + direction
            while 0 <= i < len(self.grid_deg):
                q[i] = solve(float(self.grid_deg[i]), q[i - direction])
                i += direction
        self.reach_deg = (_reach(solve, float(self.grid_deg[0]), q[0], -1),
                          _reach(solve, float(self.grid_deg[-1]), q[-1], 1))
        q_deg = np.degrees(q)
        self.dq = np.gradient(q_deg, self.grid_deg, axis=0)  # deg per deg
        self.d2q = np.gradient(self.dq, self.grid_deg, axis=0)  # deg per deg^2

    def joint_rates(self, arc_deg: FloatArray, vel: FloatArray, acc: FloatArray
                    ) -> tuple[FloatArray, FloatArray]:
        """Joint velocities and accelerations (deg/s, deg/s^2) along an arc trajectory."""
        dq = np.column_stack([np.interp(arc_deg, self.grid_deg, self.dq[:, i]) for i in range(6)])
        d2q = np.column_stack([np.interp(arc_deg, self.grid_deg, self.d2q[:, i])
                               for i in range(6)])
        return dq * vel[:, None], dq * acc[:, None] + d2q * (vel**2)[:, None]

    def arc_limits(self, lo_deg: float, hi_deg: float) -> tuple[float, float, float]:
        """Arc velocity, acceleration and jerk that no joint exceeds anywhere in [lo, hi]
        (first-order: the joint rates per degree of arc at their worst there)."""
        inside = (self.grid_deg >= lo_deg - 0.5) & (self.grid_deg <= hi_deg + 0.5)
        worst = np.max(np.abs(self.dq[inside]), axis=0)
        return (float(np.min(self.speed_limits_dps / worst)),
                float(np.min(self.accel_limits_dps2 / worst)),
                float(np.min(self.jerk_limits_dps3 / worst)))



def _reach(solve: Callable[[float, FloatArray | None], FloatArray], end_deg: float,
           q_end: FloatArray, direction: int) -> float:
    """The last arc point, from the grid's end outward in REACH_STEP_DEG steps (up to
    REACH_SEARCH_DEG), that the arm's inverse kinematics still solves (its ReachError is a
    ValueError)."""
    arc_deg, q = end_deg, q_end
    while abs(arc_deg) < REACH_SEARCH_DEG:
        try:
            q = solve(arc_deg + direction * REACH_STEP_DEG, q)
        except ValueError:
            break
        arc_deg += direction * REACH_STEP_DEG
    return round(arc_deg, 6)


def parse_motion(params: Mapping[str, str]) -> MotionSpec:
    """A motion request from query parameters; MotionRefused names what is wrong."""

    try:
        return _parse_motion(params)
    except MotionRefused:
        raise
    except QueryError as exc:  # (one kind of refusal for the runners to catch)
        raise MotionRefused(str(exc), parameter=exc.parameter, allowed=exc.allowed) from None


def _parse_motion(params: Mapping[str, str]) -> MotionSpec:
    def number(name: str, low: float, high: float) -> float:
        return query_number(params, name, allowed=f"({low:g}, {high:g}]", within=(low, high))

    def numbers(name: str, low: float, high: float) -> tuple[float, ...]:
        """A comma-separated list of plain numbers, each in (low, high]."""
        allowed = f"1 to {MOST_VALUES} numbers in ({low:g}, {high:g}], separated by commas"
        pieces = params.get(name, "").split(",")
        if len(pieces) > MOST_VALUES:
            raise QueryError(f"parameter {name} has {len(pieces)} values; allowed {allowed}",
                             parameter=name, allowed=allowed)
        return tuple(query_number({name: piece}, name, allowed=allowed, within=(low, high))
                     for piece in pieces)

    def cycles(least: int = 1) -> int:
        return whole(params, "cycles", within=(least, 100)) if "cycles" in params else 4

    arc = {"arc_deg", "radius_m"}
    allowed = {"sinusoid": {"kind", "amplitude_deg", "period_s", "cycles", "radius_m"},
               "ramp": {"kind", "velocity_dps", *arc},
               "steps": {"kind", "amplitudes_deg", "period_s", "cycles", "radius_m"},
               "chirp": {"kind", "amplitude_deg", "f0_hz", "f1_hz", "duration_s", "radius_m"},
               "ramps": {"kind", "velocities_dps", *arc},
               "manoeuvre": {"kind", "seed", "duration_s", "amplitude_deg", "radius_m"}}
    kind = choice(params, "kind", allowed)
    only(params, allowed[kind])
    default_radius = RAMP_RADIUS_M if kind in ("ramp", "ramps") else SINUSOID_RADIUS_M
    radius = number("radius_m", 0.0, 5.0) if "radius_m" in params else default_radius
    arc_deg = number("arc_deg", 0.0, 40.0) if "arc_deg" in params else 20.0
    if kind == "sinusoid":
        # Up to 45 deg: what the arm can do of it is check_motion's to say (an idealized
        # arm's 1 Hz reaches ~37 deg, beyond the predictive law's boundary at 24.5 mm).
        return MotionSpec(kind=kind, radius_m=radius,
                          amplitude_deg=number("amplitude_deg", 0.0, 45.0),
                          # Two at least: the first is the transient, and gain and phase are
                          # fitted to the ones after it (analysis.summary).
                          period_s=number("period_s", 0.0, 60.0), cycles=cycles(least=2))
    if kind == "ramp":
        return MotionSpec(kind=kind, radius_m=radius,
                          velocity_dps=number("velocity_dps", 0.0, 200.0), arc_deg=arc_deg)
    if kind == "steps":
        return MotionSpec(kind=kind, radius_m=radius,
                          amplitudes_deg=numbers("amplitudes_deg", 0.0, 20.0),
                          period_s=number("period_s", 0.0, 60.0), cycles=cycles())
    if kind == "chirp":
        return MotionSpec(kind=kind, radius_m=radius,
                          amplitude_deg=number("amplitude_deg", 0.0, 20.0),
                          f0_hz=number("f0_hz", 0.0, 10.0), f1_hz=number("f1_hz", 0.0, 10.0),
                          duration_s=number("duration_s", 0.0, 600.0))
    if kind == "ramps":
        return MotionSpec(kind=kind, radius_m=radius,
                          velocities_dps=numbers("velocities_dps", 0.0, 200.0), arc_deg=arc_deg)
    return MotionSpec(kind=kind, radius_m=radius, seed=whole(params, "seed", within=(0, 2**31)),
                      duration_s=number("duration_s", 0.0, 600.0),
                      amplitude_deg=number("amplitude_deg", 0.0, 20.0))


class MotionGenerator:
    """Yields one Setpoint per control cycle, from ruckig, until the motion has ended."""

    def __init__(self, spec: MotionSpec, arm: ArmKinematics, *, dt_s: float = 1 / CONTROL_RATE_HZ,
                 start_deg: float = 0.0, start_radius_m: float | None = None) -> None:
        self.spec = spec
        self.dt_s = dt_s
        self.start_deg = start_deg
        self.start_radius_m = spec.radius_m if start_radius_m is None else start_radius_m
        self.reference = reference(spec)
        if self.reference is not None:
            lo, hi = -self.reference.span_deg, self.reference.span_deg
            self.begin_deg = self.reference.start_deg
        else:
            lo, hi = -spec.arc_deg / 2, spec.arc_deg / 2
            self.begin_deg = lo
        lo, hi = min(lo, start_deg), max(hi, start_deg)
        self.velocity_limit, self.acceleration_limit, self.jerk_limit = arm.arc_limits(lo, hi)

    def otg(self, share: float) -> tuple[Ruckig, InputParameter, OutputParameter]:
        """A one-axis ruckig generator with `share` of the arm's arc limits."""
        otg, inp, out = Ruckig(1, self.dt_s), InputParameter(1), OutputParameter(1)
        inp.max_velocity = [share * self.velocity_limit]
        inp.max_acceleration = [share * self.acceleration_limit]
        inp.max_jerk = [share * self.jerk_limit]
        return otg, inp, out

    def __iter__(self) -> Iterator[Setpoint]:
        if abs(self.start_radius_m - self.spec.radius_m) > 1e-6:
            yield from self._radius_points()
        for point in self._arc_points():
            yield replace(point, radius_m=self.spec.radius_m)

    def _radius_points(self) -> Iterator[Setpoint]:
        otg, inp, out = Ruckig(1, self.dt_s), InputParameter(1), OutputParameter(1)
        inp.max_velocity, inp.max_acceleration, inp.max_jerk = ([x] for x in RADIUS_LIMITS)
        inp.current_position, inp.current_velocity = [self.start_radius_m], [0.0]
        inp.current_acceleration = [0.0]
        inp.target_position, inp.target_velocity, inp.target_acceleration = (
            [self.spec.radius_m], [0.0], [0.0])
        while otg.update(inp, out) == Result.Working:
            out.pass_to_input(inp)
            yield Setpoint(self.start_deg, 0.0, 0.0, "to_radius", inp.current_position[0])

    def _move(self, otg: Ruckig, inp: InputParameter, out: OutputParameter, target: float,
              phase: str) -> Iterator[Setpoint]:
        inp.target_position, inp.target_velocity, inp.target_acceleration = [target], [0.0], [0.0]
        while True:
            try:
                result = otg.update(inp, out)
            except RuckigError:
                # A move of almost nothing under very large limits (an idealized arm's) is
                # one ruckig cannot solve: the same move under a lower jerk (always within
                # the arm's limits) it can.
                if inp.max_jerk[0] < 1e-3:
                    raise
                inp.max_jerk = [inp.max_jerk[0] / 8]
                continue
            out.pass_to_input(inp)
            yield Setpoint(inp.current_position[0], inp.current_velocity[0],
                           inp.current_acceleration[0], phase)
            if result == Result.Finished:
                return

    def _arc_points(self) -> Iterator[Setpoint]:
        s = self.spec
        otg, inp, out = self.otg(POSITIONING_SHARE)
        inp.max_velocity = [min(inp.max_velocity[0], POSITIONING_MAX_DPS)]
        inp.max_acceleration = [min(inp.max_acceleration[0], POSITIONING_MAX_DPS2)]
        inp.current_position, inp.current_velocity, inp.current_acceleration = (
            [self.start_deg], [0.0], [0.0])
        begin = self.begin_deg
        yield from self._move(otg, inp, out, begin, "to_start")
        for _ in range(round(SETTLE_S / self.dt_s)):
            yield Setpoint(begin, 0.0, 0.0, "settle")
        motion_otg, motion_inp, motion_out = self.otg(1.0)
        motion_inp.current_position = [begin]
        motion_inp.current_velocity, motion_inp.current_acceleration = [0.0], [0.0]
        if self.reference is not None:
            yield from self._follow(self.reference, motion_otg, motion_inp, motion_out)
        else:
            for leg, velocity in enumerate(legs(s)):  # forward, back, forward, ...
                motion_inp.max_velocity = [velocity]
                end = s.arc_deg / 2 if leg % 2 == 0 else -s.arc_deg / 2
                yield from self._move(motion_otg, motion_inp, motion_out, end, "motion")
        inp.current_position = [motion_inp.current_position[0]]
        inp.current_velocity, inp.current_acceleration = [0.0], [0.0]
        yield from self._move(otg, inp, out, 0.0, "return")

    def _follow(self, ref: Reference, otg: Ruckig, inp: InputParameter, out: OutputParameter
                ) -> Iterator[Setpoint]:
        """Onto the reference from rest, then along it. Ruckig plans one jerk-limited move
        that meets the reference's state at the first control cycle it can; from there the
        reference itself is the setpoint (check_motion holds it within the arm's limits).
        Ruckig chasing the moving reference anew every cycle made detours where the
        reference's acceleration changes sign (up to 0.9 deg off a 0.5 deg, 3.3 Hz sinusoid)."""
        dt = self.dt_s
        steps = round(ref.duration_s / dt)
        meet, trajectory = 0, Trajectory(1)
        for n in range(1, steps + 1):
            x, v, a = (float(values[0]) for values in ref.states(np.array([n * dt])))
            inp.target_position, inp.target_velocity, inp.target_acceleration = [x], [v], [a]
            inp.minimum_duration = n * dt
            if otg.calculate(inp, trajectory) == Result.Working and \
                    trajectory.duration <= n * dt + 1e-9:
                meet = n
                break
        inp.minimum_duration = None
        state = (inp.current_position[0], inp.current_velocity[0], inp.current_acceleration[0])
        for n in range(1, meet + 1):
            position, velocity, acceleration = trajectory.at_time(n * dt)
            state = (position[0], velocity[0], acceleration[0])
            yield Setpoint(*state, "motion")
        for t in _reference_times(ref.duration_s, dt):
            for x, v, a in zip(*ref.states(t[t > meet * dt + dt / 2]), strict=True):
                state = (float(x), float(v), float(a))
                yield Setpoint(*state, "motion")
        inp.current_position, inp.current_velocity, inp.current_acceleration = (
            [state[0]], [state[1]], [state[2]])
        yield from self._move(otg, inp, out, ref.end_deg, "stop")


def brake(setpoint: Setpoint, generator: MotionGenerator) -> Iterator[Setpoint]:
    """Bring an aborted motion to rest where it is, jerk-limited."""
    otg, inp, out = generator.otg(1.0)
    inp.current_position = [setpoint.arc_deg]
    inp.current_velocity = [setpoint.velocity_dps]
    inp.current_acceleration = [setpoint.acceleration_dps2]
    inp.control_interface = ControlInterface.Velocity
    inp.target_velocity, inp.target_acceleration = [0.0], [0.0]
    while True:
        result = otg.update(inp, out)
        out.pass_to_input(inp)
        yield Setpoint(inp.current_position[0], inp.current_velocity[0],
                       inp.current_acceleration[0], "brake", setpoint.radius_m)
        if result == Result.Finished:
            return


@dataclass(frozen=True, slots=True)
class CheckedMotion:
    spec: MotionSpec
    duration_s: float
    peak_velocity_dps: float
    peak_acceleration_dps2: float
    motion_start_s: float  # when the experiment motion (not the positioning) begins
    motion_end_s: float
    cruise_s: list[tuple[float, float]]  # constant-velocity stretches of a ramp


def _span(spec: MotionSpec, ref: Reference | None) -> str:
    return f"+-{ref.span_deg:g} deg" if ref is not None else f"a {spec.arc_deg:g} deg arc"


def check_motion(spec: MotionSpec, arm: ArmKinematics, *, start_deg: float = 0.0,
                 start_radius_m: float | None = None,
                 dt_s: float = 1 / CONTROL_RATE_HZ) -> CheckedMotion:
    """Run the generator dry; refuse what the arm cannot do, saying by how much: first
    the reference's own needs (for a ramp, its fastest leg) against the arc limits, then
    every joint along the dry run."""
    generator = MotionGenerator(spec, arm, dt_s=dt_s, start_deg=start_deg,
                                start_radius_m=start_radius_m)
    ref = generator.reference
    if ref is not None:
        velocity, acceleration, jerk = reference_needs(ref, dt_s)
        needs = {"velocity": (velocity, "deg/s"), "acceleration": (acceleration, "deg/s^2"),
                 "jerk": (jerk, "deg/s^3")}
    else:
        needs = {"velocity": (max(legs(spec)), "deg/s")}
    limits = {"velocity": generator.velocity_limit, "acceleration": generator.acceleration_limit,
              "jerk": generator.jerk_limit}
    for what, (need, unit) in needs.items():
        if need > limits[what]:
            raise MotionRefused(
                f"this {spec.kind} needs an arc {what} of {need:.3g} {unit}; the arm allows "
                f"{limits[what]:.3g} {unit} over {_span(spec, ref)} at {spec.radius_m:g} m "
                f"({100 * (need / limits[what] - 1):.0f} % too much): lower the "
                f"{_LOWER[spec.kind]}")
    points = list(generator)
    arc = np.array([p.arc_deg for p in points])
    low_deg, high_deg = arm.reach_deg
    if arc.min() < low_deg or arc.max() > high_deg:
        raise MotionRefused(
            f"this {spec.kind} goes to {arc.min():.3g}..{arc.max():.3g} deg of arc; at "
            f"{spec.radius_m:g} m the arm reaches {low_deg:.3g}..{high_deg:.3g} deg: "
            + ("shorten the arc" if spec.kind in ("ramp", "ramps") else "lower the amplitude"))
    vel = np.array([p.velocity_dps for p in points])
    acc = np.array([p.acceleration_dps2 for p in points])
    joint_vel, joint_acc = arm.joint_rates(arc, vel, acc)
    for values, limit, what in ((joint_vel, arm.speed_limits_dps, "velocity"),
                                (joint_acc, arm.accel_limits_dps2, "acceleration")):
        ratio = np.max(np.abs(values), axis=0) / np.array(limit)
        worst = int(np.argmax(ratio))
        if ratio[worst] > 1.0:
            raise MotionRefused(
                f"this {spec.kind} would drive joint {worst + 1} to a {what} of "
                f"{np.max(np.abs(values[:, worst])):.0f} (limit {limit[worst]:g}), "
                f"{100 * (ratio[worst] - 1):.0f} % too much")
    phases = [p.phase for p in points]
    first, last = phases.index("motion"), len(phases) - 1 - phases[::-1].index("motion")
    cruise: list[tuple[float, float]] = []
    if ref is None:  # the stretches of each leg at its velocity
        moving = np.array([p.phase == "motion" for p in points])
        speeds = np.array(legs(spec))
        at_speed = moving & np.any(
            np.abs(np.abs(vel)[:, None] - speeds[None, :]) < 1e-6 * speeds[None, :], axis=1)
        edges = np.flatnonzero(np.diff(np.concatenate([[0], at_speed.astype(int), [0]])))
        cruise = [(float(b * dt_s), float(e * dt_s)) for b, e in zip(edges[::2], edges[1::2],
                                                                     strict=True)]
    return CheckedMotion(spec=spec, duration_s=len(points) * dt_s,
                         peak_velocity_dps=float(np.max(np.abs(vel))),
                         peak_acceleration_dps2=float(np.max(np.abs(acc))),
                         motion_start_s=first * dt_s, motion_end_s=(last + 1) * dt_s,
                         cruise_s=cruise)


def motion_plan(checked: CheckedMotion, stamp_s: float, seq: int) -> MotionPlan:
    """The plan the robot announces (and replies with) when a motion starts: the timing,
    and the parameters of its kind (the others left out)."""
    s = checked.spec
    kind = s.kind
    ref = reference(s)
    given: dict[str, Any] = {}
    if kind in ("sinusoid", "chirp", "manoeuvre"):
        given["amplitude_deg"] = s.amplitude_deg
    if kind in ("sinusoid", "steps"):
        given.update(period_s=s.period_s, cycles=s.cycles)
    if kind in ("ramp", "ramps"):
        given["arc_deg"] = s.arc_deg
    if kind == "ramp":
        given["velocity_dps"] = s.velocity_dps
    elif kind == "ramps":
        given["velocities_dps"] = list(s.velocities_dps)
    elif kind == "steps":
        given["amplitudes_deg"] = list(s.amplitudes_deg)
    elif kind == "chirp":
        given.update(f0_hz=s.f0_hz, f1_hz=s.f1_hz)
    elif kind == "manoeuvre":
        given.update(seed=s.seed, frequencies_hz=[f for f, _, _ in manoeuvre_components(s.seed)])
    if kind in ("chirp", "manoeuvre"):
        assert ref is not None
        given["reference_s"] = ref.duration_s
    return MotionPlan(stamp_s=stamp_s, seq=seq, kind=kind, radius_m=s.radius_m,
                      duration_s=checked.duration_s, motion_start_s=checked.motion_start_s,
                      motion_end_s=checked.motion_end_s, cruise_s=checked.cruise_s,
                      peak_velocity_dps=checked.peak_velocity_dps,
                      peak_acceleration_dps2=checked.peak_acceleration_dps2, **given)


class RobotCore:
    """The target robot's state: where the target is, and the motion in progress. The
    service calls `start` on a request and `step` once per control cycle (250 Hz);
    `step` returns the setpoint to send (None at rest) and the status changes to announce
    as (state, kind, detail)."""

    def __init__(self, solve: Callable[[float, float, FloatArray | None], FloatArray], *,
                 limit_scale: float = 1.0) -> None:
        self._solve = solve  # (arc_deg, radius_m, initial_q) -> joint angles, the arm's IK
        self.limit_scale = limit_scale
        self._arms: dict[float, ArmKinematics] = {}
        self._motion: Iterator[Setpoint] | None = None
        self._generator: MotionGenerator | None = None
        self._abort = False
        self.position = Setpoint(0.0, 0.0, 0.0, "rest", SINUSOID_RADIUS_M)

    @property
    def running(self) -> bool:
        return self._motion is not None

    def arm(self, radius_m: float) -> ArmKinematics:
        """The arm's joint rates per degree of arc at this radius (cached)."""
        key = round(radius_m, 4)
        if key not in self._arms:
            self._arms[key] = ArmKinematics(lambda arc, q0: self._solve(arc, radius_m, q0),
                                            radius_m, limit_scale=self.limit_scale)
        return self._arms[key]

    def start(self, params: Mapping[str, str]) -> CheckedMotion:
        """Check a requested motion and begin it; MotionRefused says why not."""
        if self._motion is not None:
            raise MotionRefused("another motion is running; wait for it to end, or stop it "
                                "with target/stop", kind="busy")
        spec = parse_motion(params)
        start = self.position
        arm = self.arm(spec.radius_m)
        checked = check_motion(spec, arm, start_deg=start.arc_deg, start_radius_m=start.radius_m)
        self._generator = MotionGenerator(spec, arm, start_deg=start.arc_deg,
                                          start_radius_m=start.radius_m)
        self._motion = iter(self._generator)
        self._abort = False
        return checked

    def request_stop(self) -> bool:
        """Brake the running motion at the next step; False when none runs."""
        self._abort = self._motion is not None
        return self._abort

    def step(self) -> tuple[Setpoint | None, list[tuple[str, str, str]]]:
        motion, generator = self._motion, self._generator
        if motion is None or generator is None:
            return None, []
        kind = generator.spec.kind
        said: list[tuple[str, str, str]] = []
        if self._abort:
            self._abort = False
            motion = self._motion = brake(self.position, generator)
            said.append(("aborting", kind, "stop requested"))
        point = next(motion, None)
        if point is None:
            aborted = self.position.phase == "brake"
            self._motion = self._generator = None
            said.append(("aborted" if aborted else "finished", kind,
                         f"at {self.position.arc_deg:.3f} deg"))
            return None, said
        self.position = point
        return point, said


class RobotLoop:
    """The target robot's service over a Bus, the same in both runners: `cycle(now_s)`
    streams the motion's setpoint to the world and logs the pose every 5th cycle (50 Hz);
    it answers target/motion (`start_motion`) and target/stop. `said` hears each status
    as it is published (the live service logs it)."""

    def __init__(self, bus: Bus, keys: Keys, core: RobotCore, now_s: Callable[[], float], *,
                 said: Callable[[MotionStatus], None] | None = None,
                 lock: AbstractContextManager[Any] | None = None) -> None:
        self.bus, self.keys, self.core, self.now_s = bus, keys, core, now_s
        # (live, queries come on Zenoh's threads while the loop steps the core)
        self._lock = lock or nullcontext()
        self._said = said
        self._seq = Sequences()
        self._log_every = round(CONTROL_RATE_HZ / POSE_LOG_RATE_HZ)
        self.cycles = 0
        self._stalled_s = 0.0  # the running motion's (fell_behind), said at its end
        bus.answer(keys.target_motion, self.start_motion)
        bus.answer(keys.target_stop, self._stop)

    def cycle(self, now_s: float) -> None:
        keys = self.keys
        with self._lock:
            point, said = self.core.step()
            position = self.core.position
        for state, kind, detail in said:
            ended = state in ("finished", "aborted")
            self.say(state, kind, detail, now_s, stalled_s=self._stalled_s if ended else 0.0)
        if point is not None:
            self.bus.publish(keys.world_cmd_arc, ArcSetpoint(
                stamp_s=now_s, seq=self._seq.next(keys.world_cmd_arc), arc_deg=point.arc_deg,
                radius_m=point.radius_m, velocity_dps=point.velocity_dps))
        if self.cycles % self._log_every == 0:
            self.bus.publish(keys.target_pose, TargetPose(
                stamp_s=now_s, seq=self._seq.next(keys.target_pose),
                target_deg=position.arc_deg, radius_m=position.radius_m))
        self.cycles += 1

    def fell_behind(self, dropped_s: float) -> None:
        """The runner's loop fell `dropped_s` behind real time and gave up catching up: the
        running motion's trajectory is that late (said when it ends: the run fails)."""
        with self._lock:
            if self.core.running:
                self._stalled_s += dropped_s

    def start_motion(self, params: Mapping[str, str]) -> MotionPlan:
        """Check and begin a motion: its plan (announced on target/status), or
        MotionRefused (busy when another motion runs)."""
        with self._lock:
            checked = self.core.start(params)
            self._stalled_s = 0.0
        now_s = self.now_s()
        plan = motion_plan(checked, now_s, self._seq.next(self.keys.target_motion))
        self.say("started", plan.kind, f"{json.dumps(dict(params))}; {checked.duration_s:.2f} "
                 f"s, the experiment motion from {checked.motion_start_s:.2f} s to "
                 f"{checked.motion_end_s:.2f} s", now_s, plan=plan)
        return plan

    def _stop(self, params: Mapping[str, str]) -> str:
        only(params, ())
        with self._lock:
            running = self.core.request_stop()
        detail = "braking the running motion to rest" if running else "no motion was running"
        return json.dumps({"stopped": running, "detail": detail})

    def say(self, state: str, kind: str, detail: str, now_s: float,
            plan: MotionPlan | None = None, stalled_s: float = 0.0) -> None:
        status = MotionStatus(stamp_s=now_s, seq=self._seq.next(self.keys.target_status),
                              state=state, kind=kind, detail=detail, plan=plan,
                              stalled_s=stalled_s)
        if self._said is not None:
            self._said(status)
        self.bus.publish(self.keys.target_status, status)
