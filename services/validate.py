"""`fixlab validate`: test the paper's bounds by driving the simulated system across them.

For one focal length, each line of the sweep holds the motion's shape and varies its size:
sinusoids at fixed frequencies along the amplitude, and ramps along the velocity. Each probe
is one run in virtual time (a fresh virtual lab, so a lost target never carries over) that
either keeps the target or loses it; the simulated boundary is the midpoint between the
largest kept and the smallest lost probe, found by stepping across the predicted boundary
and then bisecting. The predicted boundary is the paper's: E(w, A) or v T/K reaching half
the field of view.

Where the pan motor's limits bind before the field of view (at short focal lengths), a
saturation line sweeps the sinusoid's amplitude across the motor's bound (the proportional
law's: analysis.saturation; the predictive law's: analysis.predictive.sinusoid_motor_bound):
a probe saturates when a motor limit held the pan back for at least ONSET_SHARE (1 %) of the
motion, as the world counts its steps, and the simulated onset is the midpoint between the
largest probe within the limits and the smallest saturated one. Where a field-of-view line
loses the target early because the motor was at a limit, its reason says so, with the share.

The simulated lab is the defaults' unless `--config FILE.toml` (the services' schema,
protocol/config.py) says otherwise; the pan motor's limits, for example, raised so that
the field of view binds for either law at 24.5 mm:

    [world]                             # the simulated motor
    pan_max_velocity_dps = 250.0
    pan_max_acceleration_dps2 = 10000.0
    [model]                             # what the predictions take it to be
    pan_max_velocity_dps = 250.0
    pan_max_acceleration_dps2 = 10000.0

The same file is a live lab's world's `--config` (`fixlab service world --config FILE`).

A line's search is sequential (each probe decides the next), but the lines are independent:
their probes run side by side on a WorkPool (services.workpool: worker processes or a Dask
cluster), each in its own seeded lab, so the result is the same however many run at once.
"""

from __future__ import annotations

import contextlib
import math
import sys
from collections.abc import Callable, Generator
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from analysis.bounds import NotTrackable, ramp_bound, sinusoid_bound
from analysis.model import SampledLoop, model_loop
from analysis.optics import fov_deg
from analysis.saturation import ONSET_SHARE, SinusoidMotorBound, sinusoid_motor_bound
from protocol.config import ServiceConfig
from protocol.messages import FixationModel
from services.plans import ramp, sinusoid
from services.target_robot.core import MotionRefused
from services.virtual_timing import VirtualTiming, modelled_loop
from services.workpool import InProcessPool, WorkPool, describe_execution

STEPS = (0.7, 0.85, 0.95, 1.05, 1.15, 1.3)
# The sweep tests the camera's bound, not the arm's: the target is carried by an idealized
# arm this many times as fast as the Puma (whose limits keep Table 1 below the bound, as the
# paper's arm did).
ARM_LIMIT_SCALE = 4.0  # probes, as fractions of the predicted boundary
BISECTIONS = 2
MIN_FRACTION = 0.3  # the search gives up below this fraction of the prediction
SINUSOID_MOTION_S = 4.0  # enough for the steady state after the start
# `validate --grid`: Table 2's focal lengths, each at these frequencies (0.25-3 Hz) and the ramp.
GRID_FREQS_HZ = (0.25, 0.5, 0.75, 1.0, 1.5, 2.0, 2.5, 3.0)
SATURATION_BOUNDARY = (f"the smallest amplitude at which a motor limit (velocity or "
                       f"acceleration) holds the pan back for at least {ONSET_SHARE:.0%} of "
                       "the motion")


@dataclass(frozen=True, slots=True)
class Probe:
    value: float  # amplitude (deg) or velocity (deg/s)
    lost: bool
    max_visual_error_deg: float
    refused: str = ""  # the arm could not make this motion
    # The probe measured nothing it claims: its worker died, or its run failed (the run's
    # reason, services.outcome): why.
    failed: str = ""
    saturated_share: float = 0.0  # of the motion, a motor limit held the pan back

    @property
    def observed(self) -> bool:
        """Whether the probe is an observation of the boundary (kept, lost or saturated):
        a refused or failed one is none."""
        return not self.refused and not self.failed


@dataclass
class Line:
    kind: str  # "sinusoid", "ramp" or "saturation" (a sinusoid against the motor's bound)
    freq_hz: float | None
    predicted: float  # the paper's boundary: max amplitude (deg) or velocity (deg/s)
    half_fov_deg: float
    K_V: float  # the predicting model's: the image shows K_V times the angle E is about
    probes: list[Probe] = field(default_factory=list)
    simulated: float | None = None
    note: str = ""
    binding: str = ""  # a saturation line's: the limit the prediction says binds

    @property
    def unit(self) -> str:
        return "deg/s" if self.kind == "ramp" else "deg"

    @property
    def crossing(self) -> str:
        """What a probe beyond the boundary does."""
        return "saturated" if self.kind == "saturation" else "lost"

    def crossed(self, probe: Probe) -> bool:
        """Whether `probe` is beyond the line's boundary: the target lost, or for a
        saturation line the motor at a limit for ONSET_SHARE of the motion (or lost)."""
        return probe.lost or (self.kind == "saturation"
                              and probe.saturated_share >= ONSET_SHARE)

    def difference(self) -> float | None:
        return None if self.simulated is None else self.simulated / self.predicted - 1.0

    @property
    def name(self) -> str:
        if self.freq_hz is None:
            return "ramp"
        return f"{self.freq_hz:g} Hz" + (" motor" if self.kind == "saturation" else "")

    def cells(self) -> tuple[str, str, str]:
        """The line's name, its simulated boundary and its difference, as a table shows them."""
        diff = self.difference()
        return (self.name,
                f"{self.simulated:8.3f}" if self.simulated is not None else "       -",
                f"{diff:+.1%}" if diff is not None else "-")

    @property
    def predicted_in_image(self) -> float:
        """Where the error in the image, K_V E for a sinusoid (v T/K already is one for a
        ramp), reaches FOV/2: the paper's E(w, A) is the angle about the pan axis. (A
        saturation line's boundary is the motor's, whatever the image shows.)"""
        return self.predicted / self.K_V if self.kind == "sinusoid" else self.predicted


def predicted_boundary(model: FixationModel, config: ServiceConfig, focal_mm: float,
                       freq_hz: float | None) -> float:
    """The boundary `model` predicts for the head's law (config.head.law)."""
    if config.head.law == "predictive":
        from analysis import predictive

        law = predictive.Predictor.from_head(config.head)
        if freq_hz is not None:
            return predictive.sinusoid_bound(model, law, config.optics, focal_mm=focal_mm,
                                             freq_hz=freq_hz).max_amplitude_deg
        return predictive.ramp_bound(model, law, config.optics,
                                     focal_mm=focal_mm).max_velocity_dps
    if freq_hz is not None:
        return sinusoid_bound(model, config.optics, focal_mm=focal_mm, freq_hz=freq_hz,
                              margin=1.0).max_amplitude_deg
    return ramp_bound(model, config.optics, focal_mm=focal_mm, margin=1.0).max_velocity_dps


Probing = Callable[[str, float, float | None], Probe]


@dataclass(frozen=True, slots=True)
class VirtualProbe:
    """One run per probe, each in a fresh virtual lab (`config`'s, None: the lab's
    defaults) drawing its fields with `renderer`, the target carried by an arm
    `arm_limit_scale` times as fast as the Puma. Picklable, for a pool's workers."""

    focal_mm: float
    seed: int = 0
    renderer: str = "projection"
    config: ServiceConfig | None = None
    arm_limit_scale: float = ARM_LIMIT_SCALE

    def __call__(self, kind: str, value: float, freq_hz: float | None) -> Probe:
        from services.virtual import VirtualLab

        motion_s = math.nan
        if kind in ("sinusoid", "saturation"):
            assert freq_hz is not None
            period = 1.0 / freq_hz
            cycles = max(3, math.ceil(SINUSOID_MOTION_S / period))
            step = sinusoid(value, period, focal_mm=self.focal_mm, cycles=cycles)
            motion_s = cycles * period
        else:
            step = ramp(value, self.focal_mm)
        lab = VirtualLab.started(self.config, seed=self.seed,
                                 arm_limit_scale=self.arm_limit_scale, renderer=self.renderer)
        try:
            run = lab.run(step.params, focal_mm=self.focal_mm, folder=None, name=step.name)
        except MotionRefused as exc:
            return Probe(value, False, 0.0, refused=str(exc))
        if run.outcome != "completed":  # (its target lost or kept, it is no observation)
            return Probe(value, False, math.nan, failed=f"the run failed: {run.reason}")
        if math.isnan(motion_s):  # a ramp: its motion, there and back, as planned
            motion_s = run.plan.motion_end_s - run.plan.motion_start_s
        saturated_s = run.timing.pan_saturated_s if run.timing is not None else None
        share = (saturated_s / motion_s if saturated_s is not None and motion_s > 0
                 else 0.0)
        return Probe(value, run.lost, run.max_visual_error_deg, saturated_share=share)


def virtual_probe(focal_mm: float, seed: int = 0, renderer: str = "projection",
                  config: ServiceConfig | None = None, *,
                  arm_limit_scale: float = ARM_LIMIT_SCALE) -> VirtualProbe:
    """The probes of a sweep at `focal_mm`, in virtual time (VirtualProbe)."""
    return VirtualProbe(focal_mm, seed, renderer, config, arm_limit_scale)


# A line's search: yields each value to probe, is sent the probe's result.
Search = Generator[float, Probe, None]


class _OutOfProbes(Exception):
    """The line's share of the probe budget is spent."""


LINE_MIN_PROBES = 2  # a boundary needs a probe on each side of it


class ProbeBudgetError(ValueError):
    """A probe budget too small to give every line LINE_MIN_PROBES."""


def probe_shares(probes: int, lines: int) -> list[int]:
    """`probes` split over `lines` lines, as evenly as they go (the first lines get one
    more), summing to `probes`. ProbeBudgetError when a line would get fewer than
    LINE_MIN_PROBES."""
    least = LINE_MIN_PROBES * lines
    if probes < least:
        raise ProbeBudgetError(
            f"--probes {probes} is too few for {lines} lines: each needs at least "
            f"{LINE_MIN_PROBES} (a probe on each side of its boundary), so at least {least}; "
            "or fewer lines (--freq-hz, --no-ramps, --no-saturation)")
    return [probes // lines + (index < probes % lines) for index in range(lines)]


def search(line: Line, max_probes: int | None = None) -> Search:
    """Step across the predicted boundary, then bisect between the last kept and the first
    lost probe, in at most `max_probes` probes; `line` gets the probes, the simulated
    boundary and the note."""

    def run(value: float) -> Generator[float, Probe, Probe]:
        if max_probes is not None and len(line.probes) >= max_probes:
            raise _OutOfProbes
        result = yield value
        line.probes.append(result)
        return result

    try:
        yield from _search(line, run)
    except _OutOfProbes:
        kept = max((p.value for p in line.probes if p.observed and not line.crossed(p)),
                   default=None)
        lost = min((p.value for p in line.probes if p.observed and line.crossed(p)),
                   default=None)
        if kept is not None and lost is not None and kept < lost:
            line.simulated = (kept + lost) / 2
        line.note = (f"the probe budget ({max_probes} for this line) ran out"
                     + (f" between {kept:.3g} and {lost:.3g} {line.unit}"
                        if line.simulated is not None else "") + failed_probes(line))


def _search(line: Line, run: Callable[[float], Generator[float, Probe, Probe]]) -> Search:
    kept: float | None = None
    lost: float | None = None

    for fraction in STEPS:
        value = line.predicted * fraction
        result = yield from run(value)
        if result.failed:
            line.note = f"the probe at {value:.3g} {line.unit} failed: {result.failed}"
            return
        if result.refused:
            line.note = f"the arm refuses {value:.3g} {line.unit}: {result.refused}"
            break
        if line.crossed(result):
            lost = value
            break
        kept = value
    fraction = STEPS[0]
    while lost is not None and kept is None and fraction > MIN_FRACTION:
        fraction *= 0.85  # lost from the first probe on: step down until it is kept
        value = line.predicted * fraction
        result = yield from run(value)
        if result.failed:
            line.note = f"the probe at {value:.3g} {line.unit} failed: {result.failed}"
            return
        if line.crossed(result):
            lost = value
        else:
            kept = value
    if lost is not None and kept is not None:
        for _ in range(BISECTIONS):
            value = (kept + lost) / 2
            result = yield from run(value)
            if result.refused or result.failed:
                break
            if line.crossed(result):
                lost = value
            else:
                kept = value
        line.simulated = (kept + lost) / 2
    elif lost is not None:
        line.note = (f"{line.crossing} already at {lost:.3g} {line.unit}, "
                     f"{fraction:.0%} of the predicted boundary")
    elif not line.note:
        line.note = f"kept up to {kept:.3g} {line.unit}, {STEPS[-1]:.0%} of the prediction"


def failed_probes(line: Line) -> str:
    """What a line says of its failed probes, after its explanation ("" when none
    failed): they are left out of its boundary, kept and lost alike."""
    failed = [p for p in line.probes if p.failed]
    if not failed:
        return ""
    first = failed[0]
    return (f"; {len(failed)} probe{'s' if len(failed) > 1 else ''} failed and "
            f"{'were' if len(failed) > 1 else 'was'} left out (the first, at "
            f"{first.value:.3g} {line.unit}: {first.failed})")


def _probe_text(line: Line, p: Probe) -> str:
    where = line.name
    if p.failed:
        return f"  {where:>10}  {p.value:7.3f} {line.unit:<5} failed: {p.failed}"
    if line.kind == "saturation" and not p.refused:
        state = "LOST" if p.lost else "SATURATED" if line.crossed(p) else "within"
        return (f"  {where:>10}  {p.value:7.3f} {line.unit:<5} {state:<9} at a motor limit "
                f"{p.saturated_share:.1%} of the motion")
    state = "refused" if p.refused else "LOST" if p.lost else "kept"
    return (f"  {where:>10}  {p.value:7.3f} {line.unit:<5} {state:<7} largest error "
            f"{p.max_visual_error_deg:.2f} deg")


def ramp_error_per_velocity_s_of(line: Line) -> float:
    """The steady error per unit velocity the prediction used: FOV/2 over the predicted
    boundary velocity."""
    return line.half_fov_deg / line.predicted


def explain(line: Line, lab: ServiceConfig) -> str:
    """Why the simulated boundary differs from the linear model's, where it does (`lab`:
    the simulated lab's configuration, its field rate and the matcher's search window),
    and which probes failed (failed_probes; a line with no boundary: its note says why)."""
    if line.simulated is None:
        return line.note
    return _explain(line, lab) + failed_probes(line)


def _explain(line: Line, lab: ServiceConfig) -> str:
    half_fov_deg = line.half_fov_deg
    assert line.simulated is not None
    difference = line.difference()
    assert difference is not None
    if line.kind == "saturation":
        return _saturation_reason(line, lab, difference)
    lost = [p for p in line.probes if p.observed and p.lost]
    kept = [p for p in line.probes if p.observed and not p.lost]
    peak = max((p.max_visual_error_deg for p in kept), default=0.0)
    in_image = line.simulated / line.predicted_in_image - 1.0
    bound = "the paper's bound" if lab.head.law == "p" else "the predictive law's model"
    against = (f"{difference:+.0%} against {bound}"
               f"{' (within 10 %)' if abs(difference) <= 0.10 else ''}, {in_image:+.0%} against "
               "K_V E = FOV/2")
    # (a sinusoid's bound in the image is the one it is lost at: short of it by more than
    # 10 %, the motor may be why, even within 10 % of the paper's conservative bound)
    short = difference < -0.10 or (line.kind == "sinusoid" and in_image < -0.10)
    motor = _motor_reason(line, lab) if short else None
    # The P law's ramp is lost at its start whatever the motor: the steady state's text
    # below says so, with the motor's share beside it.
    if motor is not None and not (line.kind == "ramp" and lab.head.law == "p"):
        return f"{against}: {motor}"
    if line.kind == "sinusoid" and abs(in_image) <= 0.10:
        return (f"{against}: lost where the error in the image reaches FOV/2 (the largest kept "
                f"was {peak:.2f} of {half_fov_deg:.2f} deg). The image shows the angle about "
                f"the lens's nodal point, K_V = {line.K_V:g} times the angle about the pan axis "
                "that E(w, A) is, so the paper's bound, E < FOV/2, is "
                f"{1 / line.K_V - 1:.0%} conservative")
    if line.kind == "ramp" and difference < -0.10 and lab.head.law == "p":
        best = max(kept, key=lambda p: p.value)
        steady_deg = best.value * ramp_error_per_velocity_s_of(line)
        return (f"lost {abs(difference):.0%} before the prediction: at {best.value:.3g} deg/s the"
                f" model's steady error v T/K is {steady_deg:.2f} deg, but the largest was "
                f"{best.max_visual_error_deg:.2f} deg: the ramp's start (a velocity step as fast"
                f" as the arm accelerates) overshoots the steady state by "
                f"{best.max_visual_error_deg / steady_deg - 1:.0%}, which the paper's bound "
                "v T/K < FOV/2 leaves out (it holds for the steady state only)"
                + (f"; the motor was also at a limit ({motor_limits(lab)}) for "
                   f"{best.saturated_share:.0%} of that probe's motion" if motor else ""))
    if line.kind == "sinusoid" and line.freq_hz is not None and in_image < -0.10:
        # The image moves fastest as the error crosses zero: 2 pi f times its amplitude.
        per_field_deg = 2 * math.pi * line.freq_hz * half_fov_deg / lab.world.field_rate_hz
        search_margin_deg = lab.vision.search_margin_deg
        if per_field_deg > search_margin_deg * 0.9:
            return (f"{against}: near the bound the target moves {per_field_deg:.2f} deg in the"
                    " image from one field to the next, about the matcher's search window "
                    f"(+-{search_margin_deg:g} deg around the last position), so it loses the "
                    "target before its centre leaves the field: a limit of the vision, not of "
                    "the loop the model describes")
    if lab.head.law == "predictive":
        reason = _predictive_reason(line, lab, difference, in_image, peak)
        if reason is not None:
            return f"{against}: {reason}"
    if abs(difference) <= 0.10:
        return (f"{against}; the largest error kept was {peak:.2f} deg (FOV/2 = "
                f"{half_fov_deg:.2f} deg)")
    first = min(p.value for p in lost)
    return (f"{against}: at {first:.3g} {line.unit} the largest error kept was {peak:.2f} deg "
            f"of {half_fov_deg:.2f}: the start transient overshoots the steady state the model "
            "describes")


def motor_limits(lab: ServiceConfig) -> str:
    """The simulated pan motor's limits, as the tables say them."""
    return (f"{lab.world.pan_max_velocity_dps:g} deg/s, {lab.world.pan_max_acceleration_dps2:g}"
            " deg/s^2")


def _motor_reason(line: Line, lab: ServiceConfig) -> str | None:
    """Where the motor's limits, not the field of view, decided a line's boundary: the
    probes on either side of it held back by a limit for ONSET_SHARE of the motion or more
    (measured: the world counts the steps a limit held the pan back)."""
    assert line.simulated is not None
    below = [p for p in line.probes if p.observed and not p.lost and p.value < line.simulated]
    above = [p for p in line.probes if p.observed and p.lost and p.value > line.simulated]
    if not below or not above:
        return None
    kept, lost = max(below, key=lambda p: p.value), min(above, key=lambda p: p.value)
    if min(kept.saturated_share, lost.saturated_share) < ONSET_SHARE:
        return None
    return (f"the pan motor's limits bind ({motor_limits(lab)} in the simulated world): the "
            f"largest kept probe ({kept.value:.3g} {line.unit}) was at a motor limit "
            f"{kept.saturated_share:.0%} of the motion, the smallest lost ({lost.value:.3g}) "
            f"{lost.saturated_share:.0%}; held back, the pan lags more than the linear model "
            "says, until the error reaches FOV/2 (raise the limits with --config to see the "
            "field of view's bound)")


def _saturation_reason(line: Line, lab: ServiceConfig, difference: float) -> str:
    """A saturation line's simulated onset against the motor's predicted bound."""
    within = (f" (within {'5' if abs(difference) <= 0.05 else '10'} %)"
              if abs(difference) <= 0.10 else "")
    by = " by the loop's fundamental" if lab.head.law == "predictive" else ""
    text = (f"{difference:+.0%} against the motor's bound{within}:{by} the {line.binding} limit"
            f" binds first ({motor_limits(lab)} in the simulated world), before the field of "
            "view")
    if lab.head.law == "predictive" and difference < -0.10:
        text += (". The rate the law holds for each field steps at each field, and the lag "
                 "asks for more acceleration at each step than the fundamental says: the "
                 "acceleration limit is reached earlier")
    elif difference < -0.05:
        text += (". The vision places a motion-blurred target to within about a tenth of its"
                 " blur, and each field's scatter is a step of the command the linear bound "
                 "leaves out: the acceleration reaches its limit earlier")
    return text


def _predictive_reason(line: Line, lab: ServiceConfig, difference: float, in_image: float,
                       peak_deg: float) -> str | None:
    """Where the predictive law's simulated boundary departs from its model, why."""
    if line.kind == "ramp" and difference > 0.10:
        return ("kept beyond the prediction, which takes the ramp's turn back as a velocity "
                "step of 2 v from steady tracking (its largest error): the arm decelerates "
                "over several fields, a softer turn, so the model's bound is conservative")
    if (line.kind == "sinusoid" and line.freq_hz is not None and line.simulated is not None
            and in_image < -0.10):
        # Not the pan's blur: a target smeared as at this law's 1 Hz boundary (~33 px an
        # exposure) still scores above 0.6 at every focal length (tests/services/
        # test_vision_core.py); the 1 Hz loss once read so was the arm's reach (the world
        # refused setpoints past it, the plate swung), which the robot now refuses upfront.
        return (f"lost with the error in the image at {peak_deg:.2f} of {line.half_fov_deg:.2f}"
                f" deg, short of the field of view: the match scored under the vision's "
                f"threshold ({lab.vision.score_threshold:g}) in single fields, which the loop "
                "the model describes does not do (the probe's session says what the field "
                "held: world/events, the vision's scores)")
    return None


@dataclass
class Validation:
    focal_mm: float
    half_fov_deg: float
    model_source: str
    lines: list[Line]
    lab: ServiceConfig  # the simulated lab's configuration (not written to validation.json)
    execution: dict[str, Any] = field(default_factory=dict)  # how it was run: jobs, where

    def to_json(self) -> dict[str, Any]:
        return {"focal_mm": self.focal_mm, "half_fov_deg": self.half_fov_deg,
                "model": self.model_source, "law": self.lab.head.law,
                "motor": {"pan_max_velocity_dps": self.lab.world.pan_max_velocity_dps,
                          "pan_max_acceleration_dps2": self.lab.world.pan_max_acceleration_dps2},
                "execution": self.execution,
                "saturation_boundary": SATURATION_BOUNDARY,
                "lines": [{**asdict(line), "predicted_in_image": line.predicted_in_image,
                           "difference": line.difference(),
                           "ratio": (None if line.simulated is None
                                     else line.simulated / line.predicted),
                           "explanation": explain(line, self.lab)}
                          for line in self.lines]}

    def table(self) -> str:
        rows = [f"bound validation at {self.focal_mm:g} mm (FOV/2 = {self.half_fov_deg:.2f} deg;"
                f" law {self.lab.head.law}; pan motor {motor_limits(self.lab)}; predictions "
                f"from {self.model_source})",
                "   line         paper's bound   K_V E = FOV/2   simulated   difference"
                if self.lab.head.law == "p" else
                "   line         model's bound   K_V E = FOV/2   simulated   difference"]
        for line in self.lines:
            where, simulated, diff = line.cells()
            in_image = (f"{line.predicted_in_image:8.3f} {line.unit:<5}"
                        if line.kind != "saturation" else f"{'(motor)':>14}")
            rows.append(f"   {where:<10} {line.predicted:8.3f} {line.unit:<5} "
                        f"{in_image} {simulated} {diff:>9}")
            rows.append(f"            {explain(line, self.lab)}")
        if any(line.kind == "saturation" for line in self.lines):
            rows.append(f"   motor lines: the onset is {SATURATION_BOUNDARY}")
        if self.execution:
            rows.append(f"   run {describe_execution(self.execution)}")
        return "\n".join(rows)


def line_for(model: FixationModel, config: ServiceConfig, focal_mm: float,
             freq_hz: float | None) -> Line:
    """The line to sweep: a sinusoid at freq_hz (None: the ramp), its boundary predicted by
    `model` for the lab's optics (NaN and a note where the model tracks no such motion)."""
    kind = "sinusoid" if freq_hz is not None else "ramp"
    half_fov = fov_deg(focal_mm, config.optics.sensor_width_mm) / 2
    try:
        predicted = predicted_boundary(model, config, focal_mm, freq_hz)
    except NotTrackable as exc:
        return Line(kind, freq_hz, math.nan, half_fov, model.K_V, note=str(exc))
    return Line(kind, freq_hz, predicted, half_fov, model.K_V)


def lab_loop(config: ServiceConfig) -> SampledLoop:
    """How the simulated lab closes the loop: its field rate, exposure, vision latency and
    head rate, and the virtual runner's hops (services.virtual_timing)."""
    timing = VirtualTiming()
    return modelled_loop(config, config, transport_s=timing.transport_s,
                         plant_delay_s=timing.plant_delay_s)


def motor_bound(model: FixationModel, config: ServiceConfig, freq_hz: float
                ) -> SinusoidMotorBound:
    """`model`'s motor bound for a sinusoid at freq_hz under the lab's law, in the lab's
    loop (lab_loop)."""
    if config.head.law == "predictive":
        from analysis import predictive

        return predictive.sinusoid_motor_bound(
            model, predictive.Predictor.from_head(config.head), freq_hz, lab_loop(config))
    return sinusoid_motor_bound(model, freq_hz, lab_loop(config))


def saturation_line(model: FixationModel, config: ServiceConfig, view: Line) -> Line | None:
    """The motor's line at the frequency of `view` (a sinusoid's field-of-view line), where
    the motor binds first: `model`'s motor bound (motor_bound) below the field of view's.
    None where the field of view binds first."""
    if view.freq_hz is None or math.isnan(view.predicted):
        return None
    motor = motor_bound(model, config, view.freq_hz)
    if motor.max_amplitude_deg >= view.predicted:
        return None
    return Line("saturation", view.freq_hz, motor.max_amplitude_deg, view.half_fov_deg,
                model.K_V, binding=motor.binding)


def validations(focals_mm: list[float], freqs_hz: list[float], *, ramps: bool,
                model: FixationModel, config: ServiceConfig,
                probe_at: Callable[[float], Probing], pool: WorkPool | None = None,
                quiet: bool = False, probes: int | None = None, view: bool = True,
                saturation: bool = True) -> list[Validation]:
    """Sweep each line (`freqs_hz`, and the ramp) at each focal length across its predicted
    boundary (`model`'s, for `config`'s optics), with `probe_at(focal_mm)`'s probes; every
    line's probes run side by side on `pool` (default: one after the other in this process).
    `view`: the field of view's lines; `saturation`: the motor's, at the frequencies where
    it binds first (saturation_line). `probes`: at most this many in all, split as evenly
    as the lines allow (probe_shares; None: as many as each search takes); ProbeBudgetError,
    before any probe runs, when that leaves a line fewer than LINE_MIN_PROBES."""
    pool = pool or InProcessPool()
    found: list[Validation] = []
    searched: list[tuple[Line, Probing, str]] = []  # the line, its probe, its label
    for focal_mm in focals_mm:
        half_fov = fov_deg(focal_mm, config.optics.sensor_width_mm) / 2
        sines = [line_for(model, config, focal_mm, freq) for freq in freqs_hz]
        motors = [line for line in (saturation_line(model, config, sine) for sine in sines)
                  if line is not None] if saturation else []
        lines = [*(sines if view else []), *motors,
                 *([line_for(model, config, focal_mm, None)] if ramps and view else [])]
        found.append(Validation(focal_mm, half_fov, model.source, lines, config))
        label = f"{focal_mm:g} mm " if len(focals_mm) > 1 else ""
        searched += [(line, probe_at(focal_mm), label) for line in lines
                     if not math.isnan(line.predicted)]
    shares: list[int | None] = ([None] * len(searched) if probes is None or not searched
                                else list(probe_shares(probes, len(searched))))
    searches = [search(line, share) for (line, _, _), share in zip(searched, shares,
                                                                    strict=True)]
    asked: dict[str, tuple[int, float]] = {}  # by task tag: the search and the value

    def ask(index: int, value: float) -> None:
        line, probe, label = searched[index]
        tag = f"{label}line {index + 1} probe {len(line.probes) + 1} ({value:.6g} {line.unit})"
        asked[tag] = (index, value)
        pool.submit(tag, probe, line.kind, value, line.freq_hz)

    for index, started in enumerate(searches):
        with contextlib.suppress(StopIteration):  # a search that asks for no probe
            ask(index, next(started))
    while pool.pending():
        finished = pool.next_finished()
        index, value = asked.pop(str(finished.tag))
        line, _, label = searched[index]
        result: Probe = (finished.value if not finished.lost else
                         Probe(value, False, math.nan, failed=finished.lost))
        try:
            ask(index, searches[index].send(result))
        except StopIteration:
            pass
        finally:
            if not quiet:
                print(f"{label}{_probe_text(line, result)}", file=sys.stderr, flush=True)
    return found


def grid_table(found: list[Validation]) -> str:
    """One table for a grid: each line's predicted and simulated boundary, and why they
    differ where they do."""
    law = found[0].lab.head.law if found else "p"
    motor = f"; pan motor {motor_limits(found[0].lab)}" if found else ""
    # The line column as wide as its longest name ("0.25 Hz motor"), every row aligned.
    width = max([len("line"), *(len(line.name) for v in found for line in v.lines)])
    rows = [f"bound validation grid (law {law}{motor}; predictions from "
            f"{found[0].model_source if found else '-'})",
            f"   focal mm  {'line':<{width}}  {'predicted':>9} {'':5}  {'simulated':>9} "
            f"{'':5}  difference"]
    for validation in found:
        for line in validation.lines:
            where, simulated, diff_text = line.cells()
            rows.append(f"   {validation.focal_mm:8g}  {where:<{width}}  {line.predicted:9.3f} "
                        f"{line.unit:<5}  {simulated.strip():>9} {line.unit:<5}  "
                        f"{diff_text:>10}")
            diff = line.difference()
            if diff is None or abs(diff) > 0.10:
                rows.append(f"             {explain(line, validation.lab)}")
    if found and found[0].execution:
        rows.append(f"   run {describe_execution(found[0].execution)}")
    return "\n".join(rows)


def figure(validation: Validation, model: FixationModel, stem: Path) -> list[Path]:
    """The sweep drawn on figure 5, as PNG and SVG (analysis.figures draws it): for the P
    law with the motor's bound (in the lab's loop) and the saturation lines; for the
    predictive law, its boundary with the P law's beside it."""
    from analysis.figures import validation_figure  # matplotlib only when drawing

    lab, head = validation.lab, validation.lab.head
    limits = motor_limits(lab)
    if head.law == "p":
        return validation_figure(
            validation, model, stem,
            motor=lambda freq_hz: motor_bound(model, lab, freq_hz).max_amplitude_deg,
            motor_label=(f"predicted: the motor's onset (a limit, {limits}, holds the pan "
                         f"back for {ONSET_SHARE:.0%} of the motion)"))
    from analysis import predictive

    law, loop = predictive.Predictor.from_head(head), model_loop(model)
    return validation_figure(
        validation, model, stem, law_name=head.law,
        law=lambda freq_hz: predictive.error_per_amplitude(model, law, freq_hz, loop),
        motor=lambda freq_hz: motor_bound(model, lab, freq_hz).max_amplitude_deg,
        motor_label=f"predicted: the motor reaches a limit ({limits}; the loop's fundamental)")
