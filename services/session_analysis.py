"""Identification from recorded sessions: each session measured from the head's record
(analysis.identify), the models fitted, and the results written as JSON and figures.
`fixlab analyze SESSION... | --campaign DIR` and the campaigns' reports use this.

Each session's run ran under one control law (session_law). The sessions are grouped by
law and each group is fitted with its own law's model: the P law with the paper's G(s)
and the sampled-data model, the predictive law with analysis/predictive.py's, its
estimator's parameters as the head recorded them. Runs of different laws are never fitted
together: one law's model does not describe the other's loop.
"""

from __future__ import annotations

import dataclasses
import json
import math
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import msgspec
import numpy as np
from mcap.exceptions import McapError
from mcap.reader import make_reader

from analysis import predictive
from analysis.bounds import ramp_bound, sinusoid_bound
from analysis.identify import (
    Identification,
    LawModel,
    LoopTiming,
    ModelFit,
    PlantPathFit,
    RampPoint,
    SinusoidPoint,
    fit_plant_path,
    identify,
    measure_ramp,
    measure_sinusoid,
    median_loop,
)
from analysis.model import (
    closed_loop_response,
    critical_gain,
    discrete_poles,
    low_frequency_delay_s,
    model_loop,
    peak_hz,
    ramp_error_per_velocity_s,
    stability_gain,
)
from analysis.predictive import Predictor
from analysis.saturation import ramp_motor_bound_dps, sinusoid_motor_bound
from analysis.summary import acquired
from protocol.codec import decode
from protocol.config import HEAD_LAWS, PHYSICS_RATE_HZ, ServiceConfig
from protocol.keys import Keys
from protocol.messages import CHANGING_KINDS, EncoderSample, FixationModel
from protocol.model_file import IdentifiedModel
from protocol.paper import PAPER
from services.plans import TABLE2
from services.sessions import (
    SessionError,
    SessionFile,
    SessionStreams,
    recorded_config,
    recorded_details,
    recorded_prefix,
    session_streams,
)
from services.virtual_timing import VirtualTiming, modelled_loop


def measure_session(path: Path) -> SinusoidPoint | RampPoint:
    """One session's point, from its head record (SessionError: not a readable run)."""
    return _measure(session_streams(path), path.stem)


def _measure(streams: SessionStreams, name: str) -> SinusoidPoint | RampPoint:
    plan, recorded = streams.plan, streams.recorded
    keys = Keys(recorded.messages[0].key.split("/", 1)[0])
    ended = recorded.outcome
    gaps = ended.gaps.get(keys.head_record, 0)
    record_window, truth_window, cruise = streams.windows()
    t = np.array(streams.record.stamps)
    pan, error, tracking = streams.record.columns()
    config = recorded_config(recorded, "analysis") or ServiceConfig()
    if plan.kind in CHANGING_KINDS:
        raise ValueError(f"a {plan.kind} changes during the run: no frequency response or "
                         "ramp slope to fit")
    if plan.kind == "sinusoid":
        assert plan.period_s is not None and plan.amplitude_deg is not None
        truth = None
        if streams.truth.values:
            tt = np.array(streams.truth.stamps)
            target, true_pan = streams.truth.columns()
            truth = (tt, target, true_pan, truth_window)
        point: SinusoidPoint | RampPoint = measure_sinusoid(
            name, t, pan, error, tracking.astype(bool), record_window,
            freq_hz=1.0 / plan.period_s, amplitude_deg=plan.amplitude_deg,
            focal_mm=streams.focal_mm,
            T_V_s=config.model.T_V_s, K_V=config.model.K_V, gaps=gaps, truth=truth)
    else:
        assert plan.velocity_dps is not None
        point = measure_ramp(name, t, error, tracking.astype(bool), record_window, cruise,
                             focal_mm=streams.focal_mm, velocity_dps=plan.velocity_dps, gaps=gaps)
    if ended.state != "completed":
        point = _with_problem(point, f"the session is {ended.state}")
    return point


def _with_problem(point: SinusoidPoint | RampPoint, problem: str
                  ) -> SinusoidPoint | RampPoint:
    return dataclasses.replace(point, problems=(*point.problems, problem))


def session_loop(streams: SessionStreams) -> LoopTiming:
    """The loop timing a session's run had, as the sampled-data fit takes it: the one place
    that says which delays the model assumes for a run.

    Measured where the session's recorded timing (fixlab.timing) has the hops between clocks
    that relate: the plant delay is a pan command's delay in world time (its median age when
    the world took it, head -> world; less one physics step in virtual time, whose world
    steps from (n - 1) dt at n dt, where the live world steps from its slot's start) plus the
    encoder's age in the head's record (the median of each reading's first record stamp less
    its encoder stamp, from the session's own messages: no status counts it). Vision's delays
    (they cancel in the reconstructed response, and shape only the drawn one): its latency
    plus the field's way to it (the frame grabber dates the exposure from the field's
    arrival), and the visual error's way to the head less half a head cycle (the controller's
    hold holds the other half). Modelled otherwise (a session from before fixlab.timing, or
    clocks that differ, as the virtual runner's do): the virtual runner's timing as the
    session recorded it, else services.virtual_timing's, which models this machine's lab."""
    recorded = streams.recorded
    config = recorded_config(recorded, "analysis") or ServiceConfig()
    world = recorded_config(recorded, "world") or config
    modelled_timing = recorded_details(recorded.metadata, "world").get("timing", {})
    default = VirtualTiming()
    base = modelled_loop(
        config, world,
        transport_s=float(modelled_timing.get("transport_s", default.transport_s)),
        plant_delay_s=float(modelled_timing.get("plant_delay_s", default.plant_delay_s)))
    modelled_from = ("the virtual runner's timing, as the session recorded it"
                     if modelled_timing else "fixlab's model of this machine's lab "
                     "(services/virtual_timing.py)")
    timing = recorded.timing
    if timing is None:
        return LoopTiming(loop=base, source="modelled",
                          detail=f"no recorded timing: {modelled_from}")
    median_s = {name: hop.latency.p50_ms / 1e3 for name, hop in timing.hops.items()
                if hop.latency is not None}
    command_s = median_s.get("head_to_world")
    encoder_s = _encoder_age_s(streams) if command_s is not None else None
    if command_s is None or encoder_s is None:
        why = ("the head and world clocks differ" if command_s is None else
               "no encoder reading matched in the head's record")
        return LoopTiming(loop=base, source="modelled",
                          detail=f"{timing.engine} timing recorded, but {why}: {modelled_from}")
    step_s = 1.0 / PHYSICS_RATE_HZ if timing.engine == "virtual" else 0.0
    loop = dataclasses.replace(base, plant_delay_s=command_s - step_s + encoder_s)
    parts = [f"head -> world {command_s * 1e3:.2f} ms, encoder's age {encoder_s * 1e3:.2f} ms"]
    if (field_s := median_s.get("world_to_vision")) is not None:
        loop = dataclasses.replace(loop, latency_s=config.vision.latency_s + field_s)
        parts.append(f"world -> vision {field_s * 1e3:.2f} ms")
    if (error_s := median_s.get("vision_to_head")) is not None:
        loop = dataclasses.replace(loop, vision_transport_s=max(
            0.0, error_s - 0.5 / config.head.rate_hz))
        parts.append(f"vision -> head {error_s * 1e3:.2f} ms")
    return LoopTiming(loop=loop, source="measured",
                      detail=f"{timing.engine} timing, medians: " + ", ".join(parts))


def _encoder_age_s(streams: SessionStreams) -> float | None:
    """The median age of an encoder reading when the head first records it, in the motion
    (head clock less world clock: the caller knows they relate). Each reading is known by
    its pan angle; angles the world sent more than once are left out (None: none left)."""
    keys = Keys(recorded_prefix(streams.recorded))
    stamps: dict[float, float] = {}
    repeated: set[float] = set()
    for m in streams.recorded.on(keys.world_encoder):
        sample = decode(m.payload, EncoderSample)
        if sample.pan_deg in stamps:
            repeated.add(sample.pan_deg)
        stamps[sample.pan_deg] = sample.stamp_s
    begin, end = streams.windows()[0]
    pan = streams.record.columns()[0] if streams.record.values else np.array([])
    ages, seen = [], set()
    for stamp_s, pan_deg in zip(streams.record.stamps, pan.tolist(), strict=True):
        if begin <= stamp_s <= end and pan_deg in stamps and pan_deg not in repeated \
                and pan_deg not in seen:
            seen.add(pan_deg)
            ages.append(stamp_s - stamps[pan_deg])
    return float(np.median(ages)) if ages else None


def _plant_path(streams: SessionStreams, name: str) -> PlantPathFit | None:
    """The run's plant path from its head record (None for a record too short)."""
    head = recorded_config(streams.recorded, "head-controller") or ServiceConfig()
    t = np.array(streams.record.stamps)
    pan, error, tracking = streams.record.columns()
    try:  # the increments the head sent: K_C x the visual error, while tracking
        return fit_plant_path(name, t, head.head.K_C * error * tracking, pan,
                              guess=head.model)
    except ValueError:
        return None


def session_law(recorded: SessionFile) -> str:
    """The control law a session's run ran under: the one the run asked the head for (its
    experiment's `law`), else the one the head said it ran when the session opened (its
    recorded config's details: an earlier run may have switched it), else its configured
    `head.law`, else the P law (a session from before there were two)."""
    asked = recorded.experiment.get("law")
    if asked is not None:
        return asked
    running = recorded_details(recorded.metadata, "head-controller").get("law")
    if isinstance(running, str):
        return running
    head = recorded_config(recorded, "head-controller")
    return head.head.law if head is not None else "p"


def recorded_law(path: Path) -> str:
    """session_law from the session's metadata alone, its messages unread (SessionError:
    not a readable MCAP file)."""
    try:
        with open(path, "rb") as stream:
            metadata = {m.name: dict(m.metadata) for m in make_reader(stream).iter_metadata()}
    except (OSError, McapError, ValueError) as exc:
        raise SessionError(f"{path}: not a readable session ({exc})") from exc
    return session_law(SessionFile(path, metadata, []))


def law_predictor(recorded: SessionFile) -> Predictor:
    """The predictive law's estimator and gains as the session's head controller recorded
    them (its defaults where it recorded no configuration)."""
    head = recorded_config(recorded, "head-controller") or ServiceConfig()
    return Predictor.from_head(head.head)


def identify_by_law(paths: Sequence[Path], *, in_order: bool = False
                    ) -> list[Identification]:
    """Measure every session and fit, one identification per control law the sessions
    ran under (in HEAD_LAWS' order: the P law first); a session that is not a run is a
    warning. The sessions are taken by file name (their start time), or `in_order` as
    given (a campaign's plan order: its runs' numbers then do not depend on which started
    first)."""
    if not paths:
        raise SessionError("no sessions given")
    unreadable: list[str] = []
    groups: dict[str, list[tuple[Path, SessionStreams]]] = {}
    for path in (paths if in_order else sorted(paths)):
        try:
            streams = session_streams(path)
        except SessionError as exc:
            unreadable.append(f"{path.name}: not used ({exc})")
            continue
        groups.setdefault(session_law(streams.recorded), []).append((path, streams))
    found: list[Identification] = []
    for law in sorted(groups, key=lambda name: (name not in HEAD_LAWS, name)):
        try:
            found.append(_identify_law(law, groups[law], unreadable))
        except SessionError as exc:  # none of this law's sessions holds a usable run
            if len(groups) == 1:
                raise
            unreadable.append(f"the {law} law's sessions: {exc}")
    if not found:
        raise SessionError("none of the sessions holds a run: " + "; ".join(unreadable))
    return found


def identify_sessions(paths: Sequence[Path], *, in_order: bool = False) -> Identification:
    """identify_by_law for sessions of one control law (SessionError when they ran under
    several: each law's runs are identified apart)."""
    found = identify_by_law(paths, in_order=in_order)
    if len(found) > 1:
        raise SessionError("the sessions ran under different control laws ("
                           + ", ".join(f"{i.law}: {len(i.sinusoids) + len(i.ramps)} runs"
                                       for i in found)
                           + "): each law's runs are fitted with its own model, apart")
    return found[0]


def _identify_law(law: str, sessions: list[tuple[Path, SessionStreams]],
                  unreadable: list[str]) -> Identification:
    """One law's sessions measured and fitted with that law's model."""
    sinusoids: list[SinusoidPoint] = []
    ramps: list[RampPoint] = []
    unreadable = list(unreadable)
    config: ServiceConfig | None = None
    world: ServiceConfig | None = None
    timings: list[LoopTiming] = []
    plant_paths: list[PlantPathFit] = []
    predictor: Predictor | None = None
    for path, streams in sessions:
        if law == "predictive":  # one estimator's runs only: another's is another model
            recorded_predictor = law_predictor(streams.recorded)
            if predictor is not None and recorded_predictor != predictor:
                unreadable.append(f"{path.stem}: left out (its head ran the predictive law "
                                  f"with {recorded_predictor}, not the first session's "
                                  f"{predictor})")
                continue
            predictor = recorded_predictor
        record_window = streams.windows()[0]
        if not acquired(np.array(streams.record.stamps),
                        streams.record.columns()[2].astype(bool), record_window):
            unreadable.append(f"{path.stem}: left out (the target was never acquired: the "
                              "head did not track it at any time during the motion)")
            continue
        try:
            point = _measure(streams, path.stem)
        except ValueError as exc:  # a record the fits cannot use (a target that did not move)
            unreadable.append(f"{path.stem}: left out ({exc})")
            continue
        # The plant path takes the head's increments to be K_C x its visual error: the P
        # law's alone (the predictive law's are not in the record).
        if law == "p" and (plant_path := _plant_path(streams, path.stem)) is not None:
            plant_paths.append(plant_path)
        if config is None:  # the loop's configuration, from the first session
            recorded = streams.recorded
            config = recorded_config(recorded, "analysis")
            world = recorded_config(recorded, "world")
        if isinstance(point, SinusoidPoint):
            point = dataclasses.replace(point, timing=session_loop(streams))
            if not point.problems:
                assert point.timing is not None
                timings.append(point.timing)
            sinusoids.append(point)
        else:
            ramps.append(point)
    if not sinusoids and not ramps:
        raise SessionError("none of the sessions holds a run: " + "; ".join(unreadable))
    config = config or ServiceConfig()
    known = config.model
    # The runs' loop in one (each run's own is in its point, for the sampled-data fit).
    loop = median_loop(timings) if timings else session_loop(sessions[0][1]).loop
    focals = {round(p.focal_mm, 3) for p in ramps}
    sine_focals = sorted({round(p.focal_mm, 3) for p in sinusoids})
    if len(sine_focals) > 1:
        raise SessionError("the sinusoid sessions mix focal lengths ("
                           + ", ".join(f"{f:g} mm" for f in sine_focals)
                           + "): a frequency response is measured at one; analyze them apart")
    plant = None
    if world is not None:
        plant = {"T_A_s": world.world.T_A_s, "K_A": world.world.K_A}
    law_model: LawModel | None = None
    if law == "predictive":
        assert predictor is not None
        law_model = predictive.law_model(known, predictor, loop)
    elif law != "p":
        raise SessionError(f"the sessions ran under a control law fixlab has no model of "
                           f"({law!r}; it knows {', '.join(HEAD_LAWS)})")
    result = identify(sinusoids, ramps, known, loop, plant=plant, plant_paths=plant_paths,
                      law=law_model)
    result.warnings.extend(unreadable)
    if not sinusoids:
        result.warnings.append("no sinusoid sessions: no fit of G(s), no figures 4 and 5")
    if law != "p":
        result.warnings.append(f"no plant path: under the {law} law the head's commands are "
                               "not K_C x its visual error, and the record does not hold them")
    if not ramps:
        result.warnings.append("no ramp sessions: no ramp slopes, no figure 7")
    if ramps and len(focals) == 1:
        result.warnings.append(f"all ramps at one focal length ({focals.pop():g} mm)")
    return result


# --- results ---------------------------------------------------------------------------------


# The predictive law's sampled-data model rises again towards a sixth of the field rate
# (10 Hz), far past where either law tracks: its resonance is the peak below this.
LAW_PEAK_MAX_HZ = 6.0


def _fit_json(fit: ModelFit | None, law: str) -> dict[str, Any] | None:
    if fit is None:
        return None
    at_1hz = complex(fit.response(1.0))
    resonance_hz = peak_hz(fit.response, **({"max_hz": LAW_PEAK_MAX_HZ}
                                            if fit.form == "law" else {}))
    return {
        "law": law, "form": fit.form, "converged": fit.converged, "message": fit.message,
        "T_A_s": fit.T_A_s, "sigma_T_A_s": fit.sigma_T_A_s,
        "K_A": fit.K_A, "sigma_K_A": fit.sigma_K_A,
        "delay_s": fit.delay_s, "sigma_delay_s": fit.sigma_delay_s,
        "residual_rms": fit.residual_rms,
        "gain_at_1hz": abs(at_1hz),
        "phase_at_1hz_deg": math.degrees(math.atan2(at_1hz.imag, at_1hz.real)),
        "resonance_hz": resonance_hz,
        "peak_db": 20 * math.log10(abs(complex(fit.response(resonance_hz)))),
        "low_frequency_delay_s": (low_frequency_delay_s(fit.model) if fit.form == "paper"
                                  else None),
    }


def results_json(ident: Identification) -> dict[str, Any]:
    """Every number of an identification, as DESIGN.md's results.json."""
    known = ident.known
    expected = ident.ramp_slope_expected_s()
    paper_ramp = ramp_error_per_velocity_s(known)
    gains = np.linspace(0.01, 0.7, 70)
    return {
        "law": ident.law,  # the control law of every run here, and of every fit
        "law_parameters": ident.law_parameters,
        "fit": _fit_json(ident.paper_fit, "p"),
        "fit_sampled": _fit_json(ident.sampled_fit, "p"),
        "fit_law": _fit_json(ident.law_fit, ident.law),
        "extension": extension_json(ident),
        "plant": ident.plant,
        "plant_path": _plant_path_json(ident),
        "known": {"K_V": known.K_V, "K_C": known.K_C, "T_V_s": known.T_V_s,
                  "field_rate_hz": known.field_rate_hz},
        "loop": {"field_rate_hz": ident.loop.field_rate_hz, "exposure_s": ident.loop.exposure_s,
                 "latency_s": ident.loop.latency_s,
                 "vision_transport_s": ident.loop.vision_transport_s,
                 "control_rate_hz": ident.loop.control_rate_hz,
                 "plant_delay_s": ident.loop.plant_delay_s,
                 # the runs' median: the P law's sampled-data fit takes each run's own
                 # (sinusoids[].timing), another law's fit this median
                 "delays": delays_used(ident)},
        "paper": {"T_A_s": PAPER.T_A_s, "K_A": PAPER.K_A, "gain_at_1hz": PAPER.gain_at_1hz,
                  "phase_at_1hz_deg": PAPER.phase_at_1hz_deg,
                  "resonance_hz": PAPER.resonance_hz, "ramp_slope_s": paper_ramp},
        "discrete": {
            "critical_gain": critical_gain(), "stability_gain": stability_gain(),
            "ramp_error_per_velocity_s": paper_ramp,
            "poles": [{"K": float(k), "poles": [[p.real, p.imag] for p in discrete_poles(k)]}
                      for k in gains],
        },
        "ramp": {
            "slope_s": {f"{f:g}": s.slope_s for f, s in ident.ramp_slopes.items()},
            "sigma_slope_s": {f"{f:g}": s.sigma_slope_s for f, s in ident.ramp_slopes.items()},
            "expected_slope_s": expected,
            "expected_from": ("1/(K_C K_A) with the fitted K_A: T/K for K = T K_C K_A"
                              if ident.law == "p" else
                              f"the {ident.law} law's model at the fitted plant: its steady "
                              "error per velocity, lim (1 - G(s)) / s"),
            "paper_slope_s": paper_ramp,
        },
        "sinusoids": [_point_json(p) for p in ident.sinusoids],
        "ramps": [{"session": p.session, "focal_mm": p.focal_mm, "velocity_dps": p.velocity_dps,
                   "steady_errors_deg": list(p.steady_errors_deg), "problems": list(p.problems)}
                  for p in ident.ramps],
        "warnings": ident.warnings,
    }


def _plant_path_json(ident: Identification) -> dict[str, Any] | None:
    median = ident.plant_path
    if median is None:
        return None
    fields = ("delay_s", "T_A_s", "K_A", "residual_rms_deg", "signal_rms_deg")
    return {**{name: getattr(median, name) for name in fields},
            "measured_from": "each run's head record: the pan's response to the commanded "
                             "increments (median of the runs)",
            "runs": [{"session": f.session, **{n: getattr(f, n) for n in fields}}
                     for f in ident.plant_paths]}


# The extension table: Table 1's focal length, the validated frequencies and a little
# beyond, Table 2's focal lengths, and the issue's ramp velocity.
EXTENSION_FREQS_HZ = (0.2, 0.5, 1.0, 2.0, 3.0)
EXTENSION_VELOCITY_DPS = 10.0


def extension_json(ident: Identification, *, focal_mm: float = PAPER.focal_mm
                   ) -> dict[str, Any] | None:
    """For runs under another law than P: what it tracks against the P law at the same
    plant (the identified one, where its fit converged), from the functions `fixlab
    bounds` answers with for each law: the largest amplitude per frequency at `focal_mm`
    (the P law's motor bound beside), the largest ramp velocity per focal length, the
    ramp's steady error and the gain peak. None for the P law's runs."""
    if ident.law != "predictive":
        return None
    fit = ident.law_fit
    identified = fit is not None and fit.converged
    model = _extension_model(ident)
    predictor = Predictor(**ident.law_parameters)
    optics = ServiceConfig().optics
    sinusoid = []
    for freq in EXTENSION_FREQS_HZ:
        p = sinusoid_bound(model, optics, focal_mm=focal_mm, freq_hz=freq)
        q = predictive.sinusoid_bound(model, predictor, optics, focal_mm=focal_mm, freq_hz=freq)
        sinusoid.append({"freq_hz": freq, "p_max_amplitude_deg": p.max_amplitude_deg,
                         "p_motor_max_amplitude_deg":
                         sinusoid_motor_bound(model, freq).max_amplitude_deg,
                         "law_max_amplitude_deg": q.max_amplitude_deg,
                         "ratio": q.max_amplitude_deg / p.max_amplitude_deg})
    ramp = []
    for focal, _ in TABLE2:
        pr = ramp_bound(model, optics, focal_mm=focal)
        qr = predictive.ramp_bound(model, predictor, optics, focal_mm=focal)
        ramp.append({"focal_mm": focal, "p_max_velocity_dps": pr.max_velocity_dps,
                     "law_max_velocity_dps": qr.max_velocity_dps,
                     "ratio": qr.max_velocity_dps / pr.max_velocity_dps})
    p_steady = ramp_error_per_velocity_s(model) * EXTENSION_VELOCITY_DPS
    law_steady = predictive.ramp_error_per_velocity_s(model, predictor) * EXTENSION_VELOCITY_DPS
    p_peak_hz = peak_hz(lambda f: closed_loop_response(model, f))
    law_peak_hz, law_peak_db = predictive.peak(model, predictor)
    p_at_1hz = complex(closed_loop_response(model, 1.0))
    return {
        "law": ident.law, "focal_mm": focal_mm,
        "model": {"T_A_s": model.T_A_s, "K_A": model.K_A, "discrete_gain": model.discrete_gain,
                  "from": ("the plant identified under the predictive law's model"
                           if identified else "the lab's configured model (no converged fit)")},
        "sinusoid": sinusoid, "ramp": ramp,
        "p_motor_max_velocity_dps": ramp_motor_bound_dps(model),
        "ramp_steady_error": {"velocity_dps": EXTENSION_VELOCITY_DPS,
                              "p_deg": p_steady, "law_deg": law_steady,
                              "ratio": law_steady / p_steady},
        "p_at_plant": {"gain_at_1hz": abs(p_at_1hz),
                       "phase_at_1hz_deg": math.degrees(math.atan2(p_at_1hz.imag, p_at_1hz.real)),
                       "resonance_hz": p_peak_hz},
        "peak": {"p_hz": p_peak_hz,
                 "p_db": 20 * math.log10(abs(complex(closed_loop_response(model, p_peak_hz)))),
                 "law_hz": law_peak_hz, "law_db": law_peak_db},
        "computed_as": "as fixlab bounds answers with this model for law=p and law="
                       + ident.law + " (half the field of view, margin 1)",
    }


def _extension_model(ident: Identification) -> FixationModel:
    """The plant the extension compares the laws at: the identified one where the law's
    fit converged, else the lab's configured model."""
    fit = ident.law_fit
    if fit is not None and fit.converged:
        return ident.model(f"identified under the {ident.law} law")
    return ident.known


def law_error_per_amplitude(ident: Identification) -> Callable[[float], float] | None:
    """For runs under the predictive law, its |1 - G(i 2 pi f)| at the extension's plant,
    as its bounds take it (figure 5 draws its boundary with it); None for the P law."""
    if ident.law != "predictive":
        return None
    model, predictor = _extension_model(ident), Predictor(**ident.law_parameters)
    loop = model_loop(model)
    return lambda freq_hz: predictive.error_per_amplitude(model, predictor, freq_hz, loop)


def _point_json(p: SinusoidPoint) -> dict[str, Any]:
    return {"session": p.session, "freq_hz": p.freq_hz, "amplitude_deg": p.amplitude_deg,
            "gain": p.gain, "phase_deg": p.phase_deg, "sigma_gain": p.sigma_gain,
            "sigma_phase_deg": p.sigma_phase_deg, "cycles": p.cycles,
            "reconstruction_rms_deg": p.reconstruction_rms_deg, "truth_gain": p.truth_gain,
            "truth_phase_deg": p.truth_phase_deg, "problems": list(p.problems),
            "timing": _timing_json(p.timing)}


def _timing_json(timing: LoopTiming | None) -> dict[str, Any] | None:
    if timing is None:
        return None
    loop = timing.loop
    return {"source": timing.source, "detail": timing.detail,
            "plant_delay_s": loop.plant_delay_s, "vision_latency_s": loop.latency_s,
            "vision_transport_s": loop.vision_transport_s}


def delays_used(ident: Identification) -> str:
    """Which delays the sampled-data fit took: measured or modelled, in how many runs."""
    used = [p.timing for p in ident.used_sinusoids() if p.timing is not None]
    if not used:
        return "no sinusoid run used: the lab's modelled delays"
    measured = [t for t in used if t.source == "measured"]
    plant_ms = [t.loop.plant_delay_s * 1e3 for t in used]
    spread = (f"{min(plant_ms):.2f} ms" if max(plant_ms) - min(plant_ms) < 0.005 else
              f"{min(plant_ms):.2f}-{max(plant_ms):.2f} ms, median "
              f"{ident.loop.plant_delay_s * 1e3:.2f} ms")
    whose = "each run's own" if ident.law == "p" else "the runs' median"
    return (f"{whose}: measured in {len(measured)} of {len(used)} runs, modelled in "
            f"{len(used) - len(measured)} (plant delay {spread})")


def summary_table(ident: Identification) -> str:
    """The identification as a user reads it."""
    lines = [f"control law: {ident.law}" + (
        "" if ident.law == "p" else " (" + ", ".join(
            f"{name} {value:g}" for name, value in ident.law_parameters.items())
        + "; its runs fitted with its own model)")]
    used = ident.used_sinusoids()
    if ident.sinusoids:
        lines.append(f"sinusoid runs: {len(used)} of {len(ident.sinusoids)} used")
        lines.append("   freq Hz   ampl deg    gain   +-      phase deg  +-     (truth: gain, "
                     "phase; reconstruction rms)")
        for p in sorted(ident.sinusoids, key=lambda q: q.freq_hz):
            truth = (f"{p.truth_gain:.3f}, {p.truth_phase_deg:7.1f}; "
                     f"{p.reconstruction_rms_deg:.4f} deg"
                     if p.truth_gain is not None and p.truth_phase_deg is not None
                     and p.reconstruction_rms_deg is not None else "-")
            flag = "" if not p.problems else "  LEFT OUT"
            lines.append(f"   {p.freq_hz:7.3f}   {p.amplitude_deg:8.2f}  {p.gain:6.3f} "
                         f"{p.sigma_gain:6.3f}  {p.phase_deg:9.1f} {p.sigma_phase_deg:5.1f}"
                         f"     ({truth}){flag}")
    for fit, title in ((ident.paper_fit, "paper's G(s), T_V fixed"),
                       (ident.sampled_fit, "sampled-data model: the loop's holds and delays"),
                       (ident.law_fit, f"the {ident.law} law's sampled-data model, the "
                                       "plant's T_A and K_A")):
        if fit is None:
            continue
        g = complex(fit.response(1.0))
        lines.append(f"fit ({title}): T_A = {fit.T_A_s:.4f} +- {fit.sigma_T_A_s:.4f} s, "
                     f"K_A = {fit.K_A:.2f} +- {fit.sigma_K_A:.2f} 1/s, residual "
                     f"{fit.residual_rms:.4f}{'' if fit.converged else '  (NOT CONVERGED)'}")
        lines.append(f"   at 1 Hz: gain {abs(g):.3f}, phase "
                     f"{math.degrees(math.atan2(g.imag, g.real)):.1f} deg")
        if fit.form != "paper":
            lines.append(f"   delays: {delays_used(ident)}")
    if ident.plant is not None:
        lines.append(f"the simulated plant's true constants: T_A = {ident.plant['T_A_s']:.4f} s,"
                     f" K_A = {ident.plant['K_A']:.2f} 1/s")
    if (path := ident.plant_path) is not None:
        lines.append(f"plant path from the head's commands ({path.session}): delay "
                     f"{path.delay_s * 1e3:.2f} ms, T_A = {path.T_A_s:.4f} s, K_A = "
                     f"{path.K_A:.2f} 1/s, residual {path.residual_rms_deg:.4f} of "
                     f"{path.signal_rms_deg:.4f} deg")
    lines.append(f"paper: T_A = {PAPER.T_A_s:g} s, K_A = {PAPER.K_A:g}; discrete model: "
                 f"critical gain {critical_gain():.4f} (4/27), stable up to "
                 f"{stability_gain():.4f}")
    if ident.ramp_slopes:
        expected = ident.ramp_slope_expected_s()
        how = "1/(K_C K_A)" if ident.law == "p" else "by its model"
        lines.append(f"ramp slopes (expected {how} = {expected:.4f} s; the paper's T/K = "
                     f"{ramp_error_per_velocity_s(ident.known):.4f} s):")
        paper_slope = ramp_error_per_velocity_s(ident.known)
        for focal, slope in ident.ramp_slopes.items():
            # (another law's expected slope is near 0: against it a percentage says nothing)
            against = (f"{100 * slope.relative_to(expected):+.1f} %" if ident.law == "p" else
                       f"{100 * slope.slope_s / paper_slope:.1f} % of the paper's T/K")
            lines.append(f"   {focal:6.1f} mm  {slope.slope_s:.4f} +- {slope.sigma_slope_s:.4f} s"
                         f"  ({against}, {slope.points} points)")
    if (ext := extension_json(ident)) is not None:
        lines += _extension_lines(ext)
    lines += [f"warning: {w}" for w in ident.warnings]
    return "\n".join(lines)


def _extension_lines(ext: dict[str, Any]) -> list[str]:
    law = ext["law"]
    lines = [f"the {law} law against the P law at the same plant (T_A = "
             f"{ext['model']['T_A_s']:.4f} s, K_A = {ext['model']['K_A']:.2f} 1/s: "
             f"{ext['model']['from']}):",
             f"   trackable amplitude at {ext['focal_mm']:g} mm:   freq Hz     P deg  {law} deg"
             "   ratio"]
    lines += [f"   {'':34}{row['freq_hz']:7.2f}  {row['p_max_amplitude_deg']:8.2f}  "
              f"{row['law_max_amplitude_deg']:{len(law) + 4}.2f}  {row['ratio']:6.2f}"
              for row in ext["sinusoid"]]
    lines.append(f"   ramp max velocity:   focal mm    P deg/s  {law} deg/s   ratio")
    lines += [f"   {'':18}{row['focal_mm']:9.1f}  {row['p_max_velocity_dps']:9.2f}  "
              f"{row['law_max_velocity_dps']:{len(law) + 6}.2f}  {row['ratio']:6.2f}"
              for row in ext["ramp"]]
    steady, peak = ext["ramp_steady_error"], ext["peak"]
    lines.append(f"   steady ramp error at {steady['velocity_dps']:g} deg/s: P "
                 f"{steady['p_deg']:.3f} deg, {law} {steady['law_deg']:.4f} deg "
                 f"({100 * steady['ratio']:.1f} % of P)")
    lines.append(f"   gain peak: P {peak['p_db']:.2f} dB at {peak['p_hz']:.2f} Hz, {law} "
                 f"{peak['law_db']:.2f} dB at {peak['law_hz']:.2f} Hz")
    return lines


def write_results(ident: Identification, folder: Path, *, focal_mm: float = PAPER.focal_mm,
                  extra: dict[str, Any] | None = None) -> list[Path]:
    """results.json (with `extra` merged in) and the figures (PNG and SVG) in `folder`."""
    from analysis import figures  # matplotlib only here

    folder.mkdir(parents=True, exist_ok=True)
    written = [folder / "results.json"]
    written[0].write_text(json.dumps({**results_json(ident), **(extra or {})}, indent=2),
                          encoding="utf-8")
    if ident.fit is not None and ident.fit.converged:
        used = len(ident.used_sinusoids())
        form = ("paper's G(s) form" if ident.law == "p" else
                f"the plant's T_A and K_A under the {ident.law} law's model")
        model = ident.model(f"identified from {used} sinusoid and {len(ident.ramps)} ramp "
                            f"sessions of the {ident.law} law ({folder.resolve()}), {form}, "
                            f"T_V = {ident.known.T_V_s * 1e3:g} ms")
        (folder / "model.json").write_bytes(msgspec.json.format(
            msgspec.json.encode(IdentifiedModel(model=model))))
        written.append(folder / "model.json")
    if ident.sinusoids:
        written += figures.figure4(ident, folder / "figure4")
        written += figures.figure5(ident, folder / "figure5", focal_mm=focal_mm,
                                   law=law_error_per_amplitude(ident))
    if ident.ramps:
        written += figures.figure7(ident, folder / "figure7")
    return written

