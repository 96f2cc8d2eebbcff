"""A campaign's report page (report/report.html): what was identified, with its
uncertainties, against the paper; the figures with captions that say what they show; how
the campaign was run (runner, seed, the lab's settings as the sessions recorded them),
with which software (versions, git commit) and a link to every run's session.

The page is rendered from templates/report.html (Jinja2, autoescaped: a run name or a
reason is text, never markup). `write_report` identifies the campaign from its sessions
and writes results.json, the figures and the page; calling it again on a finished
campaign's folder rebuilds them.
"""

from __future__ import annotations

import json
import os
import subprocess
import time
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any
from urllib.parse import quote

import jinja2
import msgspec
import numpy as np
from mcap.exceptions import McapError
from mcap.reader import make_reader

from analysis.figures import with_sigma, zoom_run_figure
from analysis.optics import fov_deg
from analysis.predictive import Predictor
from analysis.zoom_run import ZoomSummary, summarize, zoom_trace
from protocol.codec import DecodeError, decode
from protocol.config import ServiceConfig
from protocol.keys import Keys
from protocol.messages import (
    CHANGING_KINDS,
    MotionPlan,
    SessionInfo,
    SessionTiming,
    Spread,
    ZoomControlStatus,
)
from services.analysis_service.core import AnalysisCore
from services.outcome import DEFAULT_LIMITS, session_problems, timing_notes
from services.params import QueryError
from services.sessions import (
    SessionError,
    SessionFile,
    openable_path,
    recorded_config,
    recorded_prefix,
    session_streams,
    summary_path,
)
from services.workpool import package_versions

if TYPE_CHECKING:
    from services.campaign import Campaign

FOCAL_MM_OF_TABLE1 = 24.5  # figures 4 and 5 are drawn at Table 1's focal length
SERVICES = ("world", "vision", "head-controller", "target-robot", "recorder")
CONFIG_METADATA = "fixlab.config."  # a session's recorded configuration, one per service

_ENVIRONMENT = jinja2.Environment(
    loader=jinja2.PackageLoader("services", "templates"),
    autoescape=True,  # every value is text: names, reasons and captions cannot inject markup
    undefined=jinja2.StrictUndefined,
    trim_blocks=True,
    lstrip_blocks=True,
)


# --- numbers ---------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class Row:
    quantity: str
    fit: str  # the paper's G(s) fitted, T_V fixed
    sampled: str  # the sampled-data model fitted
    paper: str
    reference: str  # the simulated plant's true constant, or the expected value


def result_columns(results: dict[str, Any]) -> tuple[str, str, str, str]:
    """The heads of result_rows' four value columns."""
    law = results.get("law", "p")
    if law == "p":
        return ("fit, paper's G(s) (T_V = 50 ms)", "fit, sampled-data model", "paper",
                "simulated plant / expected")
    return (f"fit, the {law} law's sampled-data model", "the P law's G(s) at the same plant",
            "paper (P law)", "simulated plant / expected")


def result_rows(results: dict[str, Any]) -> list[Row]:
    """The identified numbers beside the paper's, each with its one-sigma uncertainty
    where the fit gives one (for another law than P: its fit beside the P law's model at
    the same plant)."""
    if results.get("law", "p") != "p":
        return _law_rows(results)
    fit = results.get("fit") or {}
    sampled = results.get("fit_sampled") or {}
    paper = results["paper"]
    plant = results.get("plant") or {}

    def fitted(entry: dict[str, Any], name: str) -> str:
        return with_sigma(entry.get(name), entry.get(f"sigma_{name}"))

    rows = [
        Row("T_A (s)", fitted(fit, "T_A_s"), fitted(sampled, "T_A_s"),
            with_sigma(paper["T_A_s"]), with_sigma(plant.get("T_A_s"))),
        Row("K_A (1/s)", fitted(fit, "K_A"), fitted(sampled, "K_A"), with_sigma(paper["K_A"]),
            with_sigma(plant.get("K_A"))),
        Row("gain at 1 Hz", with_sigma(fit.get("gain_at_1hz")),
            with_sigma(sampled.get("gain_at_1hz")), with_sigma(paper["gain_at_1hz"]), "-"),
        Row("phase at 1 Hz (deg)", with_sigma(fit.get("phase_at_1hz_deg")),
            with_sigma(sampled.get("phase_at_1hz_deg")), with_sigma(paper["phase_at_1hz_deg"]),
            "-"),
        Row("resonance (Hz)", with_sigma(fit.get("resonance_hz")),
            with_sigma(sampled.get("resonance_hz")), with_sigma(paper["resonance_hz"]), "-"),
        Row("residual rms of |G| (fit)", with_sigma(fit.get("residual_rms")),
            with_sigma(sampled.get("residual_rms")), "-", "-"),
        Row("critical gain (4/27)", with_sigma(results["discrete"]["critical_gain"]), "-",
            with_sigma(4 / 27), "-"),
        Row("stability gain", with_sigma(results["discrete"]["stability_gain"]), "-",
            with_sigma(0.618), "-"),
    ]
    path = results.get("plant_path")
    if path is not None:
        rows += [
            Row("plant path from the head's commands: T_A (s)", with_sigma(path["T_A_s"]), "-",
                "-", with_sigma(plant.get("T_A_s"))),
            Row("plant path: K_A (1/s)", with_sigma(path["K_A"]), "-", "-",
                with_sigma(plant.get("K_A"))),
            Row("plant path: delay (ms); beside it the sampled-data fit's (the runs' median, "
                "see the timing below)", with_sigma(path["delay_s"] * 1e3),
                with_sigma(results["loop"]["plant_delay_s"] * 1e3), "-", "-"),
        ]
    return rows + _ramp_rows(results)


def _ramp_rows(results: dict[str, Any]) -> list[Row]:
    """A row per focal length's ramp slope (every law's table ends with them)."""
    ramp, paper = results["ramp"], results["paper"]
    sigmas = ramp.get("sigma_slope_s", {})
    return [Row(f"ramp slope at {focal} mm (s)", with_sigma(slope, sigmas.get(focal)), "-",
                with_sigma(paper["ramp_slope_s"]), with_sigma(ramp["expected_slope_s"]))
            for focal, slope in ramp["slope_s"].items()]


def _law_rows(results: dict[str, Any]) -> list[Row]:
    fit = results.get("fit_law") or {}
    p_law = (results.get("extension") or {}).get("p_at_plant", {})
    peak = (results.get("extension") or {}).get("peak", {})
    paper = results["paper"]
    plant = results.get("plant") or {}

    def fitted(name: str) -> str:
        return with_sigma(fit.get(name), fit.get(f"sigma_{name}"))

    rows = [
        Row("T_A (s)", fitted("T_A_s"), "-", with_sigma(paper["T_A_s"]),
            with_sigma(plant.get("T_A_s"))),
        Row("K_A (1/s)", fitted("K_A"), "-", with_sigma(paper["K_A"]),
            with_sigma(plant.get("K_A"))),
    ]
    rows += [Row(quantity, with_sigma(fit.get(name)), with_sigma(p_law.get(name)),
                 with_sigma(paper[name]), "-")
             for quantity, name in (("gain at 1 Hz", "gain_at_1hz"),
                                    ("phase at 1 Hz (deg)", "phase_at_1hz_deg"),
                                    ("resonance (Hz)", "resonance_hz"))]
    rows += [Row("gain peak (dB)", with_sigma(fit.get("peak_db")), with_sigma(peak.get("p_db")),
                 "-", "-"),
             Row("residual rms of |G| (fit)", with_sigma(fit.get("residual_rms")), "-", "-", "-")]
    return rows + _ramp_rows(results)


@dataclass(frozen=True, slots=True)
class Extension:
    """Another law against the P law at the same plant, as the page's tables show it."""

    law: str
    focal_mm: float
    plant: str  # where the plant's constants come from
    sinusoid: list[tuple[str, str, str, str, str]]  # freq, P, law, ratio, P's motor bound
    ramp: list[tuple[str, str, str, str]]  # focal, P, law, ratio
    steady: tuple[str, str, str, str]  # velocity, P, law, law / P
    peak: tuple[str, str]  # P, law: "x dB at f Hz"


def extension(results: dict[str, Any]) -> Extension | None:
    ext = results.get("extension")
    if not ext:
        return None
    model = ext["model"]
    steady, peak = ext["ramp_steady_error"], ext["peak"]
    return Extension(
        law=ext["law"], focal_mm=ext["focal_mm"],
        plant=f"T_A = {model['T_A_s']:.4f} s, K_A = {model['K_A']:.2f} 1/s ({model['from']})",
        sinusoid=[(f"{r['freq_hz']:g}", f"{r['p_max_amplitude_deg']:.2f}",
                   f"{r['law_max_amplitude_deg']:.2f}", f"{r['ratio']:.2f}",
                   f"{r['p_motor_max_amplitude_deg']:.2f}") for r in ext["sinusoid"]],
        ramp=[(f"{r['focal_mm']:g}", f"{r['p_max_velocity_dps']:.2f}",
               f"{r['law_max_velocity_dps']:.2f}", f"{r['ratio']:.2f}") for r in ext["ramp"]],
        steady=(f"{steady['velocity_dps']:g}", f"{steady['p_deg']:.3f}", f"{steady['law_deg']:.4f}",
                f"{100 * steady['ratio']:.1f} %"),
        peak=(f"{peak['p_db']:.2f} dB at {peak['p_hz']:.2f} Hz",
              f"{peak['law_db']:.2f} dB at {peak['law_hz']:.2f} Hz"))


# --- figures ---------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class FigureEntry:
    src: str  # the PNG, relative to the page
    vector: str | None  # the SVG beside it
    caption: str


def _fitted_text(fit: dict[str, Any] | None) -> str:
    if not fit or not fit.get("converged"):
        return "no converged fit"
    return (f"T_A = {with_sigma(fit['T_A_s'], fit['sigma_T_A_s'])} s, "
            f"K_A = {with_sigma(fit['K_A'], fit['sigma_K_A'])} 1/s")


@dataclass(frozen=True)
class _CaptionFacts:
    """What every law's captions say of the runs: the sinusoids used and left out, half
    the field of view at Table 1's focal length, the fit, and the ramp slopes."""

    used: list[dict[str, Any]]
    left: int
    left_text: str
    half_fov: float
    fit: dict[str, Any] | None
    identified: bool
    ramp: dict[str, Any]
    slopes: str


def _caption_facts(results: dict[str, Any], fit_key: str) -> _CaptionFacts:
    sinusoids = results.get("sinusoids", [])
    used = [p for p in sinusoids if not p["problems"]]
    left = len(sinusoids) - len(used)
    fit = results.get(fit_key)
    ramp = results["ramp"]
    return _CaptionFacts(
        used, left, f"; {left} left out, see the warnings" if left else "",
        fov_deg(FOCAL_MM_OF_TABLE1, ServiceConfig().optics.sensor_width_mm) / 2, fit,
        bool(fit and fit.get("converged")), ramp,
        "; ".join(f"{focal} mm: {with_sigma(s, ramp.get('sigma_slope_s', {}).get(focal))} s"
                  for focal, s in ramp["slope_s"].items()))


def figure_captions(results: dict[str, Any]) -> dict[str, str]:
    """What each figure shows, in words and with the numbers drawn in it."""
    if results.get("law", "p") != "p":
        return _law_captions(results)
    facts = _caption_facts(results, "fit")
    used, left, left_text, half_fov = facts.used, facts.left, facts.left_text, facts.half_fov
    fit, identified, ramp, slopes = facts.fit, facts.identified, facts.ramp, facts.slopes
    return {
        "figure4": (
            f"Figure 4. Frequency response of the fixating system (focal length "
            f"{FOCAL_MM_OF_TABLE1:g} mm, target at 1.34 m): gain and phase of the camera's pan "
            "against the target reconstructed from the head controller's record, for the "
            f"{len(used)} sinusoid runs used (circles, ± 1 sigma{left_text}). Overlaid: the "
            f"paper's G(s) fitted with T_V held at 50 ms ({_fitted_text(fit)}; blue), the "
            "sampled-data model with the lab's field-rate holds fitted "
            f"({_fitted_text(results.get('fit_sampled'))}; green), and the paper's own G(s), "
            "T_A = 0.025 s, K_A = 55 1/s (dashed red, drawn over the fits), with the paper's "
            "1 Hz point (+15 %, -37°; red cross). The two lower panels are the measured "
            "points minus each fit, in gain (dB) and phase (°)."),
        "figure5": (
            "Figure 5. Lines of constant visual error E(ω, A) = A |1 - G(iω)|, 1° apart, over "
            "the target's frequency (log scale) and amplitude, for the "
            + ("identified" if identified else "paper's") + " model. The thick red line is "
            f"where the error reaches half the field of view at {FOCAL_MM_OF_TABLE1:g} mm "
            f"({half_fov:.2f}°): motions below it keep the target in view. Circles: the "
            f"sinusoid runs made (Table 1){', crosses: those left out' if left else ''}."),
        "figure7": (
            "Figure 7. Steady-state visual error of the constant-velocity runs against the "
            "target's velocity, one panel per focal length: forward stretches (circles) and "
            "backward (squares), the least-squares lines through both (slopes " + slopes
            + "), and the paper's T/K = "
            f"{with_sigma(ramp['paper_slope_s'])} s (dotted red). The expected slope with "
            f"the identified K_A is 1/(K_C K_A) = {with_sigma(ramp['expected_slope_s'])} s; "
            "the paper found its slopes within 5 % of T/K."),
    }


def _law_captions(results: dict[str, Any]) -> dict[str, str]:
    """figure_captions for runs under another law than P."""
    law = results["law"]
    facts = _caption_facts(results, "fit_law")
    used, left, left_text, half_fov = facts.used, facts.left, facts.left_text, facts.half_fov
    fit, identified, ramp, slopes = facts.fit, facts.identified, facts.ramp, facts.slopes
    one_hz = next((r for r in (results.get("extension") or {}).get("sinusoid", [])
                   if r["freq_hz"] == 1.0), None)
    at_one_hz = (f" At 1 Hz it keeps {one_hz['law_max_amplitude_deg']:.1f}° in view against "
                 f"the P law's {one_hz['p_max_amplitude_deg']:.1f}° "
                 f"({one_hz['ratio']:.2f} times)." if one_hz else "")
    return {
        "figure4": (
            f"Figure 4. Frequency response of the fixating system under the {law} law (focal "
            f"length {FOCAL_MM_OF_TABLE1:g} mm, target at 1.34 m): gain and phase of the "
            "camera's pan against the target reconstructed from the head controller's record, "
            f"for the {len(used)} sinusoid runs used (circles, ± 1 sigma{left_text}). "
            f"Overlaid: the {law} law's sampled-data model with the plant's T_A and K_A "
            f"fitted ({_fitted_text(fit)}; blue), and the P law's G(s) on the same plant "
            "(dashed grey), for comparison: the paper's own curve and 1 Hz point are the P "
            "law's and are not drawn. The two lower panels are the measured points minus "
            "the fit, in gain (dB) and phase (°)."),
        "figure5": (
            "Figure 5. Lines of constant visual error E(ω, A) = A |1 - G(iω)|, 1° apart, over "
            f"the target's frequency (log scale) and amplitude, for the {law} law's "
            + ("identified" if identified else "configured") + " model. The thick red line "
            f"is where its error reaches half the field of view at {FOCAL_MM_OF_TABLE1:g} mm "
            f"({half_fov:.2f}°): motions below it keep the target in view; the dotted grey "
            "line is the same boundary for the P law on the same plant." + at_one_hz
            + f" Circles: the sinusoid runs made{', crosses: those left out' if left else ''}."),
        "figure7": (
            "Figure 7. Steady-state visual error of the constant-velocity runs under the "
            f"{law} law against the target's velocity, one panel per focal length: forward "
            "stretches (circles) and backward (squares), the least-squares lines through both "
            f"(slopes {slopes}), the {law} law's own steady error per velocity by its model, "
            f"{with_sigma(ramp['expected_slope_s'])} s (dashed green: about zero, since it "
            "estimates the target's velocity and feeds it forward), and the P law's T/K = "
            f"{with_sigma(ramp['paper_slope_s'])} s (dotted red), for comparison."),
    }


def figure_entries(figures: Iterable[str], results: dict[str, Any]) -> list[FigureEntry]:
    names = set(figures)
    captions = figure_captions(results)
    return [FigureEntry(f"{stem}.png", f"{stem}.svg" if f"{stem}.svg" in names else None,
                        captions.get(stem, stem))
            for stem in sorted({Path(name).stem for name in names if name.endswith(".png")})]


# --- auto-zoomed runs ------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class ZoomRun:
    """A run the zoom controller zoomed: its numbers and its figure."""

    name: str
    margin: float
    summary: ZoomSummary
    figure: FigureEntry
    changing: bool  # its motion changed during the run (steps, chirp, ramps, manoeuvre)
    # What analysis/zoom recommends for its motion (a constant one; None for a changing one,
    # or one the lens cannot hold), from the recorded analysis service's model and lens.
    recommended_mm: float | None

    @property
    def settled_vs_recommended(self) -> float | None:
        """The settled focal length's difference from the recommendation, as a fraction."""
        if self.recommended_mm is None:
            return None
        return self.summary.settled_focal_mm / self.recommended_mm - 1.0

    def to_json(self) -> dict[str, Any]:
        s = self.summary
        return {"name": self.name, "margin": self.margin, "mean_focal_mm": s.mean_focal_mm,
                "settled_focal_mm": s.settled_focal_mm, "losses": s.losses,
                "largest_error_deg": s.largest_error_deg,
                "largest_error_fraction": s.largest_error_fraction,
                "fixed_best_mm": s.fixed_best_mm, "changing": self.changing,
                "recommended_mm": self.recommended_mm,
                "settled_vs_recommended": self.settled_vs_recommended}


@dataclass(frozen=True, slots=True)
class ChangingZoom:
    """The runs whose motion changed, together: the longest fixed focal length that keeps
    the target in view in every one of them, and each one's auto mean against it."""

    fixed_mm: float
    mean_focal_mm: list[float]

    @property
    def ratios(self) -> list[float]:
        return [mean / self.fixed_mm for mean in self.mean_focal_mm]

    def to_json(self) -> dict[str, Any]:
        return {"fixed_mm": self.fixed_mm, "mean_focal_mm": self.mean_focal_mm,
                "ratios": self.ratios}


def changing_zoom(zoomed: Sequence[ZoomRun]) -> ChangingZoom | None:
    """The changing motions' figure (None: no changing motion, or one lost: its largest
    error is then the search's, not the motion's)."""
    changing = [z for z in zoomed if z.changing]
    if not changing or any(z.summary.losses for z in changing):
        return None
    return ChangingZoom(min(z.summary.fixed_best_mm for z in changing),
                        [z.summary.mean_focal_mm for z in changing])


def recommended_focal_mm(recorded: SessionFile, plan: MotionPlan, margin: float
                         ) -> float | None:
    """What analysis/zoom answers for the run's constant motion, from the analysis service's
    recorded configuration (its model and lens; the defaults if it was not recorded)."""
    config = recorded_config(recorded, "analysis") or ServiceConfig()
    core = AnalysisCore(config.model, config.optics, Predictor.from_head(config.head))
    try:
        reply = core.zoom_for_run(plan, margin, recorded.experiment.get("law", "p"))
    except QueryError:
        return None
    return reply.focal_mm if reply is not None else None


def _may_be_auto_zoomed(path: Path) -> bool:
    """False when the session's summary says its run was not auto-zoomed; True when it says
    it was, or cannot say (no summary, unreadable: the session itself is read then)."""
    try:
        info = msgspec.json.decode(summary_path(path).read_bytes(), type=SessionInfo)
    except (OSError, msgspec.DecodeError):
        return True
    return info.experiment.get("zoom") == "auto"


def zoom_runs(sessions: Iterable[Path], report_dir: Path) -> list[ZoomRun]:
    """Each session of a run with `zoom = auto`: its focal length (zoom/status) and visual
    error (the head's record) over the motion, both on the recorder's clock (the record by
    its own stamps, offset); the figure drawn into report_dir as zoom-N.png/.svg. A session
    that cannot be read is left out, and so is one that did not record what its run claims
    (services.outcome.session_problems: not completed, its data streams with gaps)."""
    found: list[ZoomRun] = []
    for path in sessions:
        if not _may_be_auto_zoomed(path):
            continue  # (its summary says so: reading every stream of it would take seconds)
        try:
            streams = session_streams(path)
        except SessionError:
            continue
        recorded = streams.recorded
        if recorded.experiment.get("zoom") != "auto":
            continue
        keys = Keys(recorded_prefix(recorded))
        if session_problems(recorded.outcome, keys):
            continue
        focal_t, focal = [], []
        for m in recorded.on(keys.zoom_status):
            try:
                status = decode(m.payload, ZoomControlStatus)
            except DecodeError:
                continue
            if status.active:
                focal_t.append(m.envelope.received_s)
                focal.append(status.focal_mm)
        config = recorded_config(recorded, "zoom-controller") or ServiceConfig()
        plan, start = streams.plan, streams.started_s
        _, error, tracking = streams.record.columns()
        # The head's own stamps, brought onto the recorder's clock by their least-delayed
        # offset: the receive times bunch when the recorder falls behind, and a 27 ms stretch
        # not tracking measured on them lasted 128 ms (a loss that was not).
        record_t_s = np.array(streams.record.stamps) - streams.record.clock_offset_s()
        trace = zoom_trace(record_t_s, error, tracking,
                           np.array(focal_t), np.array(focal),
                           (start + plan.motion_start_s, start + plan.motion_end_s),
                           config.optics)
        if not len(trace.t_s) or not focal:
            continue
        name = path.stem
        margin = float(recorded.experiment.get("zoom_margin", "nan"))
        stem = f"zoom-{len(found) + 1}"
        zoom_run_figure(trace, report_dir / stem, f"{name}: auto zoom, margin {margin:g}")
        summary = summarize(trace, config.optics)
        caption = (
            f"Run {name}, zoomed by the zoom controller (margin {margin:g}): the focal length "
            "it set (top) and the head's visual error against ± half the field of view at "
            "the focal length of the moment (bottom, green), over the motion; stretches the "
            f"head was not tracking in black. Mean focal length "
            f"{summary.mean_focal_mm:.1f} mm, settled {summary.settled_focal_mm:.1f} mm, "
            f"{summary.losses} losses, largest error {summary.largest_error_fraction:.2f} of "
            "FOV/2.")
        found.append(ZoomRun(name, margin, summary,
                             FigureEntry(f"{stem}.png", f"{stem}.svg", caption),
                             changing=plan.kind in CHANGING_KINDS,
                             recommended_mm=recommended_focal_mm(recorded, plan, margin)))
    return found


# --- the timing each run had -----------------------------------------------------------

HOPS = ("world_to_vision", "vision_to_head", "head_to_world")


@dataclass(frozen=True, slots=True)
class RunTiming:
    """One run's timing as its session recorded it (fixlab.timing), as the page shows it."""

    number: int
    name: str
    state: str  # how the run ended (campaign.json's): its timing is a failed run's too
    reason: str
    engine: str  # "live", "virtual", or "not recorded"
    head_period: str  # "p50 / p99 / max" ms
    missed: str
    hops: list[str]  # HOPS' latencies, "p50 / p99" ms, or why none
    dropped: str  # "n of m"
    real_time_factor: str
    delays: str  # the delays the sampled-data fit took for this run
    notes: list[str]  # where the timing left what the model assumes (outcome.timing_notes)
    timing: SessionTiming | None

    def to_json(self) -> dict[str, Any]:
        return {"run": self.number, "name": self.name, "state": self.state,
                "reason": self.reason, "delays_in_fit": self.delays,
                "notes": self.notes, "timing": (msgspec.to_builtins(self.timing)
                                                if self.timing is not None else None)}


@dataclass(frozen=True, slots=True)
class CampaignTiming:
    runs: list[RunTiming]
    summary: list[str]  # the campaign's worst, in sentences
    virtual: bool  # any run's timing is the virtual runner's time line

    @property
    def flagged(self) -> int:
        return sum(bool(r.notes) for r in self.runs)

    @property
    def recorded(self) -> int:
        """How many runs' sessions recorded their timing."""
        return sum(r.timing is not None for r in self.runs)


def _ms(value: float) -> str:
    return f"{value:.2f}"


def _spread(spread: Spread | None, *, maximum: bool = False) -> str:
    if spread is None:
        return "-"
    text = f"{_ms(spread.p50_ms)} / {_ms(spread.p99_ms)}"
    return text + f" / {_ms(spread.max_ms)}" if maximum else text


def _hop_text(timing: SessionTiming, name: str) -> str:
    hop = timing.hops.get(name)
    if hop is None:
        return "-"
    if hop.latency is not None:
        return _spread(hop.latency)
    return "clocks differ" if not hop.comparable else "none in the motion"


def run_timing(number: int, name: str, timing: SessionTiming | None, delays: str, *,
               state: str, reason: str) -> RunTiming:
    """One run's row: its timing, beside how the run ended (`state`, `reason`)."""
    if timing is None:
        return RunTiming(number, name, state, reason, "not recorded", "-", "-",
                         ["-"] * len(HOPS), "-", "-", delays, [], None)
    total = (timing.fields or 0) + (timing.fields_dropped or 0)
    return RunTiming(
        number, name, state, reason, timing.engine, _spread(timing.head_period, maximum=True),
        "-" if timing.head_missed is None else str(timing.head_missed),
        [_hop_text(timing, hop) for hop in HOPS],
        "-" if timing.fields_dropped is None else f"{timing.fields_dropped} of {total}",
        "-" if timing.real_time_factor is None else f"{timing.real_time_factor:.4f}",
        delays, timing_notes(timing), timing)


def _fit_delays(results: dict[str, Any]) -> dict[str, str]:
    """Each sinusoid run's delays in the sampled-data fit (results.json), by session name."""
    found = {}
    for point in results.get("sinusoids", []):
        timing = point.get("timing")
        if timing:
            left = " (run left out)" if point["problems"] else ""
            found[point["session"]] = (f"{timing['source']}: plant "
                                       f"{timing['plant_delay_s'] * 1e3:.2f} ms{left}")
    return found


def campaign_timing(campaign: Campaign, results: dict[str, Any]) -> CampaignTiming:
    """Every run's recorded timing (the runs whose session this machine can open), the
    delays the fit took for it, and the campaign's worst in a few sentences."""
    from services.campaign import local_sessions

    delays = _fit_delays(results)
    rows = []
    for record in campaign.runs:
        if not record.session:
            continue
        path = Path(openable_path(record.session, campaign.folder / "sessions",
                                  local_sessions()))
        timing = _metadata_file(path).timing
        rows.append(run_timing(record.index + 1, record.name, timing,
                               delays.get(path.stem, "not in the sampled-data fit"),
                               state=record.state, reason=record.reason))
    return CampaignTiming(rows, _timing_summary(rows),
                          any(r.engine == "virtual" for r in rows))


def _timing_summary(rows: Sequence[RunTiming]) -> list[str]:
    timed = [(r, r.timing) for r in rows if r.timing is not None]
    if not timed:
        return ["No run's session recorded its timing (sessions from before fixlab.timing)."]
    lines = []
    periods = [(t.head_period.p99_ms, r) for r, t in timed if t.head_period is not None]
    if periods:
        worst, run = max(periods, key=lambda x: x[0])
        missed = sum(t.head_missed or 0 for _, t in timed)
        lines.append(f"head loop period p99 at worst {_ms(worst)} ms (run {run.number}), "
                     f"{missed} cycles missed in all")
    for hop in HOPS:
        p99 = [(h.latency.p99_ms, r) for r, t in timed
               if (h := t.hops.get(hop)) is not None and h.latency is not None]
        label = hop.replace("_to_", " -> ")
        if p99:
            worst, run = max(p99, key=lambda x: x[0])
            lines.append(f"{label} p99 at worst {_ms(worst)} ms (run {run.number})")
        elif any(hop in t.hops for _, t in timed):
            lines.append(f"{label}: no latency (the clocks differ in every run)")
    dropped = sum(t.fields_dropped or 0 for _, t in timed)
    fields = sum((t.fields or 0) + (t.fields_dropped or 0) for _, t in timed)
    factors = [t.real_time_factor for _, t in timed if t.real_time_factor is not None]
    lines.append(f"{dropped} of {fields} camera fields dropped"
                 + (f"; real-time factor {min(factors):.4f} at the lowest" if factors else ""))
    flagged = sum(bool(r.notes) for r, _ in timed)
    lines.append(f"{flagged} of {len(timed)} runs left the timing the model assumes"
                 if flagged else f"every one of the {len(timed)} runs kept the timing the "
                 "model assumes")
    unfinished = [r for r, _ in timed if r.state != "completed"]
    if unfinished:  # (their timing is what they had; their numbers are in no result)
        lines.append(f"{len(unfinished)} of the {len(timed)} runs did not complete ("
                     + ", ".join(f"run {r.number} {r.state}" for r in unfinished)
                     + "): their timing is counted above, their numbers are not in the "
                     "results")
    return lines


# --- how it was run --------------------------------------------------------------------


def _metadata_file(path: Path) -> SessionFile:
    """A session's metadata alone (not its messages): empty for one that cannot be read."""
    try:
        with open(path, "rb") as stream:
            records = {m.name: dict(m.metadata) for m in make_reader(stream).iter_metadata()}
    except (OSError, McapError, ValueError, KeyError, AssertionError):
        records = {}
    return SessionFile(path, records, [])


def session_configs(path: Path) -> dict[str, dict[str, Any]]:
    """Each service's recorded configuration record (config, mode, details), read from the
    session's metadata alone (not its messages); empty for a session that cannot be read."""
    return {name[len(CONFIG_METADATA):]: json.loads(entry["json"])
            for name, entry in _metadata_file(path).metadata.items()
            if name.startswith(CONFIG_METADATA)}


def _values(found: Iterable[Any]) -> str:
    """The distinct values seen, in order: one value, or all of them."""
    distinct = list(dict.fromkeys(json.dumps(v) if isinstance(v, dict | list) else v
                                  for v in found))
    return ", ".join(str(v) for v in distinct) if distinct else "not recorded"


@dataclass(frozen=True, slots=True)
class RunSettings:
    rows: list[tuple[str, str]]  # (setting, the values the sessions recorded)
    seeds: list[int]  # the world seeds, distinct, in order

    def to_json(self) -> dict[str, Any]:
        return {"seeds": self.seeds, **dict(self.rows)}


def run_settings(sessions: list[Path]) -> RunSettings:
    """The lab's settings as the sessions recorded them: the seed, the renderer, rates,
    the simulated plant and each service's clock."""
    configs = [c for c in (session_configs(p) for p in sessions) if c]
    if not configs:
        return RunSettings([("recorded settings", "no readable session")], [])

    def of(service: str, *keys: str) -> list[Any]:
        found = []
        for config in configs:
            value: Any = config.get(service)
            for key in keys:
                value = value.get(key) if isinstance(value, dict) else None
            if value is not None:
                found.append(value)
        return found

    rows = [
        ("mode (as recorded)", _values(of("world", "mode"))),
        ("world seed", _values(of("world", "config", "world", "seed"))
         + f" (in {len(configs)} sessions)"),
        ("renderer", _values(of("world", "details", "renderer"))),
        ("physics rate (Hz)", _values(of("world", "details", "physics_rate_hz"))),
        ("target arm PhysX rate (Hz)", _values(of("world", "details", "arm_physics_rate_hz"))),
        ("field rate (Hz)", _values(of("world", "config", "world", "field_rate_hz"))),
        ("head controller rate (Hz)", _values(of("head-controller", "config", "head",
                                                 "rate_hz"))),
        ("K_C", _values(of("head-controller", "config", "head", "K_C"))),
        ("vision latency (s)", _values(of("vision", "config", "vision", "latency_s"))),
        ("simulated plant T_A (s), K_A (1/s)",
         _values(f"{t}, {k}" for t, k in zip(of("world", "config", "world", "T_A_s"),
                                             of("world", "config", "world", "K_A"),
                                             strict=False))),
        ("arm limit scale", _values(of("world", "config", "world", "arm_limit_scale"))),
        ("image noise (DN)", _values(of("world", "config", "world", "noise_dn"))),
    ]
    for service in SERVICES:
        offsets = of(service, "config", "clock_offset_s")
        drifts = of(service, "config", "clock_drift_ppm")
        if offsets:
            rows.append((f"{service} clock: offset (s), drift (ppm)",
                         _values(f"{o:+g}, {d:+g}" for o, d in zip(offsets, drifts,
                                                                   strict=False))))
    seeds = list(dict.fromkeys(int(s) for s in of("world", "config", "world", "seed")))
    return RunSettings(rows, seeds)


def _git(source: Path, *args: str) -> str | None:
    try:
        done = subprocess.run(["git", "-C", str(source), *args], capture_output=True,
                              text=True, timeout=10, check=False)
    except (OSError, subprocess.SubprocessError):
        return None
    return done.stdout.strip() if done.returncode == 0 else None


@dataclass(frozen=True, slots=True)
class Software:
    versions: dict[str, str]
    commit: str | None  # None: not run from a git checkout
    dirty_files: int  # tracked files changed since the commit

    def to_json(self) -> dict[str, Any]:
        return {"versions": self.versions, "commit": self.commit,
                "dirty_files": self.dirty_files}


def software() -> Software:
    """The versions and the git commit of the software doing the identification."""
    versions = package_versions()
    source = Path(__file__).resolve().parent.parent
    # Only the checkout this code runs from (an installed wheel may sit in another repository).
    commit = _git(source, "rev-parse", "HEAD") if (source / ".git").exists() else None
    changed = _git(source, "status", "--porcelain", "--untracked-files=no") if commit else None
    return Software(versions, commit, len(changed.splitlines()) if changed else 0)


def session_link(session: str | None, page_dir: Path) -> str | None:
    """A link to a run's session from the page: relative when the session is under the
    page's campaign folder (the folder can then be moved or served as a whole), else a
    file: URI."""
    if not session:
        return None
    path = Path(session).resolve()
    if path.is_relative_to(page_dir.resolve().parent):
        # Percent-encoded: a name's ':' or '#' never reads as a scheme or a fragment.
        return quote(Path(os.path.relpath(path, page_dir.resolve())).as_posix())
    return path.as_uri()


def reproduce_command(campaign: Campaign, seeds: list[int]) -> str:
    """The command that runs this campaign again (a virtual one, to the same numbers)."""
    if campaign.runner != "virtual":
        return f"fixlab campaign {campaign.plan} --out {campaign.folder}"
    seed = f" --seed {seeds[0]}" if len(seeds) == 1 else ""
    return f"fixlab campaign {campaign.plan} --virtual{seed} --out NEW-FOLDER"


# --- the page --------------------------------------------------------------------------


def render_report(results: dict[str, Any], figures: Iterable[str], campaign: Campaign,
                  *, settings: RunSettings, made_with: Software, page_dir: Path,
                  zoomed: Sequence[ZoomRun] = (), changing: ChangingZoom | None = None,
                  timing: CampaignTiming | None = None) -> str:
    """The report page as HTML (every value escaped)."""
    timings = [(f"time: {name[:-2]} (s)", f"{value:.1f}") if name.endswith("_s") else
               (name, f"{value:,.0f}") for name, value in campaign.timings.items()]
    runs = [{"number": r.index + 1, "name": r.name, "focal_mm": r.step.focal_mm, "state": r.state,
             "reason": r.reason, "wall_s": r.wall_s,
             "session": Path(r.session).name if r.session else None,
             "href": session_link(r.session, page_dir)} for r in campaign.runs]
    return _ENVIRONMENT.get_template("report.html").render(
        campaign=campaign, completed=sum(r.state == "completed" for r in campaign.runs),
        rows=result_rows(results), columns=result_columns(results),
        law=results.get("law", "p"), extension=extension(results),
        other_laws=results.get("other_laws", {}),
        figures=figure_entries(figures, results),
        warnings=results.get("warnings", []), settings=settings, timings=timings,
        software=made_with, reproduce=reproduce_command(campaign, settings.seeds), runs=runs,
        zoomed=zoomed, changing=changing, timing=timing, limits=DEFAULT_LIMITS,
        hops=[h.replace("_to_", " -> ") for h in HOPS],
        delays=(results.get("loop") or {}).get("delays"),
        written_at=time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime()))


def write_report(campaign: Campaign) -> tuple[Path, str]:
    """Identify from the campaign's completed sessions and write report/ (results.json,
    model.json, the figures, report.html); returns the page and the printed summary."""
    from services.campaign import campaign_sessions
    from services.session_analysis import identify_by_law, summary_table, write_results

    sessions = campaign_sessions(campaign.folder)
    # A plan may run some runs under another law: each law's runs are identified apart,
    # the first law's on the page, the others' in a folder of their own beside it.
    ident, *others = identify_by_law(sessions, in_order=True)
    made_with = software()
    settings = run_settings(sessions)
    about = {"campaign": {"plan": campaign.plan, "runner": campaign.runner,
                          "timings": campaign.timings, "sittings": campaign.sittings,
                          "settings": settings.to_json(),
                          "software": made_with.to_json(),
                          "failed_runs": [r.name for r in campaign.runs
                                          if r.state != "completed"]}}
    other_laws = {}
    for other in others:
        write_results(other, campaign.report_dir / other.law, focal_mm=FOCAL_MM_OF_TABLE1)
        other_laws[other.law] = {"results": f"{other.law}/results.json",
                                 "runs": len(other.sinusoids) + len(other.ramps)}
    written = write_results(ident, campaign.report_dir, focal_mm=FOCAL_MM_OF_TABLE1,
                            extra={**about, **({"other_laws": other_laws} if others else {})})
    zoomed = zoom_runs(sessions, campaign.report_dir)
    results = json.loads(written[0].read_text(encoding="utf-8"))
    timing = campaign_timing(campaign, results)
    # (results.json says them too)
    results["run_timing"] = {"runs": [r.to_json() for r in timing.runs],
                             "summary": timing.summary}
    changing = changing_zoom(zoomed)
    if zoomed:
        results["zoom_runs"] = [z.to_json() for z in zoomed]
    if changing is not None:
        results["zoom_changing"] = changing.to_json()
    written[0].write_text(json.dumps(results, indent=2), encoding="utf-8")
    page = campaign.report_dir / "report.html"
    page.write_text(render_report(results, [p.name for p in written], campaign,
                                  settings=settings, made_with=made_with,
                                  page_dir=campaign.report_dir, zoomed=zoomed,
                                  changing=changing, timing=timing),
                    encoding="utf-8")
    return page, "\n".join(summary_table(i) for i in (ident, *others))
