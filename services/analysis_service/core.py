"""The analysis service's pure core: parse a query's parameters, answer from the model.

No I/O and no clock: the runner passes the stamp in and sends what comes back.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass

import msgspec
from scipy.optimize import brentq

from analysis import predictive
from analysis.bounds import (
    NotTrackable,
    ramp_bound,
    ramp_error_deg,
    recommend_zoom,
    sinusoid_bound,
    sinusoid_error_deg,
)
from analysis.model import critical_gain, loop_gain, low_frequency_delay_s, stability_gain
from analysis.saturation import SinusoidMotorBound, ramp_motor_bound_dps, sinusoid_motor_bound
from protocol.config import HEAD_LAWS, HeadConfig
from protocol.messages import (
    BoundsReply,
    FixationModel,
    ModelReply,
    MotionPlan,
    Optics,
    ZoomReply,
)
from protocol.model_file import IdentifiedModel as IdentifiedModel
from services.params import QueryError as QueryError  # (where the other modules found it)
from services.params import choice, number, only

# Accepted ranges of the query parameters. A sinusoid above the field rate's Nyquist frequency
# cannot be seen by a 59.94 Hz vision system at all.
MAX_AMPLITUDE_DEG = 90.0
MAX_VELOCITY_DPS = 1000.0


@dataclass(frozen=True, slots=True)
class _Range:
    low: float
    high: float
    low_inclusive: bool = False
    high_inclusive: bool = True

    def contains(self, value: float) -> bool:
        above = value >= self.low if self.low_inclusive else value > self.low
        below = value <= self.high if self.high_inclusive else value < self.high
        return above and below

    def text(self) -> str:
        left = "[" if self.low_inclusive else "("
        right = "]" if self.high_inclusive else ")"
        return f"{left}{self.low:g}, {self.high:g}{right}"


def parse_model_file(raw: bytes, where: str) -> FixationModel:
    """The model in a model.json, checked (model_problems); QueryError says what is wrong
    with it."""
    try:
        model = msgspec.json.decode(raw, type=IdentifiedModel).model
    except (msgspec.DecodeError, msgspec.ValidationError) as exc:
        raise QueryError(f"{where} is not an identified model.json: {str(exc)[:200]}",
                         parameter="path") from None
    problems = model_problems(model)
    if problems:
        raise QueryError(f"{where}: not a usable model: " + "; ".join(problems),
                         parameter="path", allowed=MODEL_ALLOWED)
    return model


MODEL_ALLOWED = ("K_V, K_C, K_A, T_A_s, field_rate_hz positive and finite; T_V_s >= 0; "
                 "a stable loop: discrete_gain in (0, (sqrt 5 - 1)/2) and G(s)'s gain "
                 "margin above 1")


def continuous_gain_margin(model: FixationModel) -> float:
    """1 / |L(i w)| at the phase crossover of the open loop L(s) = K_V K_C K_A e^(-T_V s) /
    (s (T_A s + 1)) (infinite without a delay: its phase never reaches -180 deg). G(s) is
    stable when this is above 1."""
    if model.T_V_s == 0:
        return math.inf

    def phase_past_180(w: float) -> float:
        return math.pi / 2 - math.atan(w * model.T_A_s) - w * model.T_V_s

    # The phase falls from -90 deg and passes -180 deg before w = pi / (2 T_V).
    w = float(brentq(phase_past_180, 1e-12, math.pi / (2 * model.T_V_s)))
    return w * math.hypot(1.0, w * model.T_A_s) / loop_gain(model)


def model_problems(model: FixationModel) -> list[str]:
    """What makes a model unusable for bounds and zoom (an empty list: nothing)."""
    problems = [f"{name} = {getattr(model, name)!r} must be positive and finite"
                for name in ("K_V", "K_C", "K_A", "T_A_s", "field_rate_hz",
                             "pan_max_velocity_dps", "pan_max_acceleration_dps2")
                if not (math.isfinite(getattr(model, name)) and getattr(model, name) > 0)]
    if not (math.isfinite(model.T_V_s) and model.T_V_s >= 0):
        problems.append(f"T_V_s = {model.T_V_s!r} must be >= 0 and finite")
    limit = stability_gain()
    if not (math.isfinite(model.discrete_gain) and 0 < model.discrete_gain < limit):
        problems.append(f"discrete_gain = {model.discrete_gain!r}: the discrete loop is "
                        f"stable only for 0 < K < {limit:.4f}")
    if not problems:
        margin = continuous_gain_margin(model)
        if margin <= 1.0:
            problems.append(f"G(s) is unstable: gain margin {margin:.3f} (K_V K_C K_A = "
                            f"{loop_gain(model):.3g} 1/s with T_A = {model.T_A_s:g} s and "
                            f"T_V = {model.T_V_s:g} s)")
    return problems


class AnalysisCore:
    """Answers bounds, zoom and model queries from one model and one lens, for the head's
    laws (`law=p`, the default, or `law=predictive` with `predictor`'s parameters)."""

    def __init__(self, model: FixationModel, optics: Optics,
                 predictor: predictive.Predictor | None = None) -> None:
        self.model = model
        self.optics = optics
        self.predictor = predictor or predictive.Predictor.from_head(HeadConfig())
        nyquist = model.field_rate_hz / 2.0
        self._ranges = {
            "focal_mm": _Range(optics.focal_min_mm, optics.focal_max_mm, low_inclusive=True),
            "freq_hz": _Range(0.0, nyquist, high_inclusive=False),
            "velocity_dps": _Range(0.0, MAX_VELOCITY_DPS),
            "amplitude_deg": _Range(0.0, MAX_AMPLITUDE_DEG),
            "margin": _Range(0.0, 1.0),
        }
        self._units = {"focal_mm": "mm", "freq_hz": "Hz", "velocity_dps": "deg/s",
                       "amplitude_deg": "deg", "margin": "x FOV/2"}

    # --- parameters ---------------------------------------------------------------------

    def _number(self, params: Mapping[str, str], name: str) -> float:
        allowed = f"{self._ranges[name].text()} {self._units[name]}"
        if name == "focal_mm":
            allowed += " (the lens's range)"
        r = self._ranges[name]
        return number(params, name, allowed=allowed, within=(r.low, r.high),
                      low_inclusive=r.low_inclusive, high_inclusive=r.high_inclusive)

    def _margin(self, params: Mapping[str, str]) -> float:
        return self._number(params, "margin") if "margin" in params else 1.0

    @staticmethod
    def _law(params: Mapping[str, str]) -> str:
        return choice(params, "law", HEAD_LAWS) if "law" in params else "p"

    @staticmethod
    def _one_of(params: Mapping[str, str], first: str, second: str) -> str:
        given = [name for name in (first, second) if name in params]
        if len(given) != 1:
            raise QueryError(
                f"give exactly one of {first} (sinusoid) or {second} (constant velocity)",
                parameter=first if not given else second, allowed=f"{first} | {second}")
        return given[0]

    # --- queries ------------------------------------------------------------------------

    def bounds(self, params: Mapping[str, str], *, stamp_s: float, seq: int) -> BoundsReply:
        """What is trackable at `focal_mm`: the largest amplitude at `freq_hz`, or the largest
        constant velocity (and whether `velocity_dps` is within it)."""
        only(params, {"focal_mm", "freq_hz", "velocity_dps", "margin", "law"})
        focal_mm = self._number(params, "focal_mm")
        motion = self._one_of(params, "freq_hz", "velocity_dps")
        margin = self._margin(params)
        law = self._law(params)
        if motion == "freq_hz":
            freq_hz = self._number(params, "freq_hz")
            s = (sinusoid_bound(self.model, self.optics, focal_mm=focal_mm, freq_hz=freq_hz,
                                margin=margin) if law == "p" else
                 predictive.sinusoid_bound(self.model, self.predictor, self.optics,
                                           focal_mm=focal_mm, freq_hz=freq_hz, margin=margin))
            motor = self._motor_sinusoid(law, freq_hz)
            binding = "" if motor is None else (
                "field of view" if s.max_amplitude_deg <= motor.max_amplitude_deg
                else f"motor {motor.binding}")
            return BoundsReply(motion="sinusoid", fov_deg=s.fov_deg, limit_deg=s.limit_deg,
                               freq_hz=freq_hz, gain=s.gain, phase_deg=s.phase_deg,
                               error_per_amplitude=s.error_per_amplitude,
                               max_amplitude_deg=s.max_amplitude_deg, stamp_s=stamp_s, seq=seq,
                               focal_mm=focal_mm, margin=margin, model=self.model, law=law,
                               motor_max_amplitude_deg=(None if motor is None
                                                        else motor.max_amplitude_deg),
                               binding=binding)
        velocity_dps = self._number(params, "velocity_dps")
        if law == "p":
            r = ramp_bound(self.model, self.optics, focal_mm=focal_mm, margin=margin)
            error = ramp_error_deg(self.model, velocity_dps)
        else:
            r = predictive.ramp_bound(self.model, self.predictor, self.optics,
                                      focal_mm=focal_mm, margin=margin)
            error = predictive.ramp_error_deg(self.model, self.predictor, velocity_dps)
        motor_dps = ramp_motor_bound_dps(self.model) if law == "p" else None
        binding = "" if motor_dps is None else (
            "field of view" if r.max_velocity_dps <= motor_dps else "motor velocity")
        return BoundsReply(motion="ramp", fov_deg=r.fov_deg, limit_deg=r.limit_deg,
                           velocity_dps=velocity_dps, max_velocity_dps=r.max_velocity_dps,
                           predicted_error_deg=error,
                           trackable=error < r.limit_deg and (
                               motor_dps is None or abs(velocity_dps) <= motor_dps),
                           stamp_s=stamp_s, seq=seq, focal_mm=focal_mm, margin=margin,
                           model=self.model, law=law, motor_max_velocity_dps=motor_dps,
                           binding=binding)

    def _motor_sinusoid(self, law: str, freq_hz: float) -> SinusoidMotorBound | None:
        """The motor's bound at `freq_hz` (the proportional law's: None for another)."""
        if law != "p":
            return None
        try:
            return sinusoid_motor_bound(self.model, freq_hz)
        except ValueError as exc:
            raise QueryError(str(exc), parameter="freq_hz", allowed="a number > 0") from None

    def zoom(self, params: Mapping[str, str], *, stamp_s: float, seq: int) -> ZoomReply:
        """The longest focal length that keeps the motion within margin x FOV/2."""
        only(params, {"amplitude_deg", "freq_hz", "velocity_dps", "margin", "law"})
        motion = self._one_of(params, "freq_hz", "velocity_dps")
        margin = self._margin(params)
        law = self._law(params)
        amplitude_deg = freq_hz = velocity_dps = None
        if motion == "freq_hz":
            freq_hz = self._number(params, "freq_hz")
            amplitude_deg = self._number(params, "amplitude_deg")
            error = (sinusoid_error_deg(self.model, freq_hz, amplitude_deg) if law == "p" else
                     predictive.sinusoid_error_deg(self.model, self.predictor, freq_hz,
                                                   amplitude_deg))
        else:
            if "amplitude_deg" in params:
                raise QueryError("amplitude_deg goes with freq_hz, not with velocity_dps",
                                 parameter="amplitude_deg", allowed="freq_hz + amplitude_deg")
            velocity_dps = self._number(params, "velocity_dps")
            error = (ramp_error_deg(self.model, velocity_dps) if law == "p" else
                     predictive.ramp_error_deg(self.model, self.predictor, velocity_dps))
        motor_deg = motor_dps = None
        beyond = False
        if law == "p" and freq_hz is not None and amplitude_deg is not None:
            motor = self._motor_sinusoid(law, freq_hz)
            motor_deg = motor.max_amplitude_deg if motor is not None else None
            beyond = motor_deg is not None and abs(amplitude_deg) > motor_deg
        elif law == "p" and velocity_dps is not None:
            motor_dps = ramp_motor_bound_dps(self.model)
            beyond = abs(velocity_dps) > motor_dps
        try:
            choice = recommend_zoom(self.optics, predicted_error_deg=error, margin=margin)
        except NotTrackable as exc:
            raise QueryError(str(exc), parameter=motion,
                             allowed="a motion the widest focal length keeps in view") from None
        return ZoomReply(stamp_s=stamp_s, seq=seq,
                         motion="sinusoid" if freq_hz is not None else "ramp",
                         focal_mm=choice.focal_mm, fov_deg=choice.fov_deg, margin=margin,
                         predicted_error_deg=choice.predicted_error_deg,
                         limit_deg=choice.limit_deg, lens_limited=choice.lens_limited,
                         model=self.model, law=law, amplitude_deg=amplitude_deg, freq_hz=freq_hz,
                         velocity_dps=velocity_dps, motor_max_amplitude_deg=motor_deg,
                         motor_max_velocity_dps=motor_dps,
                         binding="" if law != "p" else "motor" if beyond else
                         "lens" if choice.lens_limited else "field of view")

    def zoom_for_run(self, plan: MotionPlan, margin: float, law: str = "p"
                     ) -> ZoomReply | None:
        """What `zoom` answers for the constant motion a run made (a sinusoid or a ramp, as
        the target robot accepted it); None for a motion that changes during the run.
        QueryError where `zoom` refuses it."""
        if plan.kind == "sinusoid" and plan.amplitude_deg is not None and plan.period_s:
            motion = {"amplitude_deg": repr(plan.amplitude_deg),
                      "freq_hz": repr(1.0 / plan.period_s)}
        elif plan.kind == "ramp" and plan.velocity_dps is not None:
            motion = {"velocity_dps": repr(plan.velocity_dps)}
        else:
            return None
        return self.zoom({**motion, "margin": repr(margin), "law": law}, stamp_s=0.0, seq=0)

    def model_info(self, params: Mapping[str, str], *, stamp_s: float, seq: int) -> ModelReply:
        """The model in use, where it came from, and the figures derived from it."""
        only(params, set())
        return ModelReply(stamp_s=stamp_s, seq=seq, model=self.model, optics=self.optics,
                          low_frequency_delay_s=low_frequency_delay_s(self.model),
                          critical_gain=critical_gain(), stability_gain=stability_gain())
