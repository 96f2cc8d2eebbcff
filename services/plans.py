"""Experiment plans as data: a plan is a sequence of runs (each: zoom, record, motion,
follow, stop), built from the paper's tables or from a user's TOML file, and carried out by
either runner (services.campaign).

A TOML plan is a list of `[[run]]` tables. Any value may be a list; a table stands for
every combination of its lists, repeated `repeat` times:

    [[run]]
    kind = "sinusoid"
    amplitude_deg = 1.0
    period_s = [1.0, 0.8]
    focal_mm = 24.5
    cycles = 8            # optional (default: enough for 8 s of motion, at least 3)

    [[run]]
    kind = "ramp"
    velocity_dps = [2, 4, 6]
    focal_mm = [19.9, 39.8]
    arc_deg = 20          # optional
    repeat = 2

Motions that change during the run take their own keys (services.target_robot.core says
what each does). For `steps` and `ramps` the list is the motion's sequence itself (a list
of lists stands for several runs):

    [[run]]
    kind = "steps"        # amplitude steps at one period
    amplitudes_deg = [1, 3, 1.5]
    period_s = 1.0
    cycles = 2            # optional: per amplitude (default 4)

    [[run]]
    kind = "chirp"        # the frequency swept from f0 to f1
    amplitude_deg = 1.0
    f0_hz = 0.2
    f1_hz = 1.0
    duration_s = 8

    [[run]]
    kind = "ramps"        # one leg of the arc per velocity, back and forth
    velocities_dps = [5, 15, 8]
    arc_deg = 20          # optional

    [[run]]
    kind = "manoeuvre"    # a seeded sum of sinusoids, faded in from rest
    seed = [1, 2]
    duration_s = 8
    amplitude_deg = 2.0
"""

from __future__ import annotations

import dataclasses
import itertools
import math
import tomllib
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

from protocol.keys import Keys
from protocol.messages import MotionPlan, MotionStatus, SessionInfo
from services.outcome import Problem, describe, judge, session_problems
from services.run_result import RunError, RunResult

SINUSOID_FOCAL_MM = 24.5  # the paper's sinusoid runs (section 4)
TABLE1: tuple[tuple[float, tuple[float, ...]], ...] = (  # amplitude (deg), periods (s)
    (5.0, (10.0, 9.0, 8.0, 7.0, 6.0, 5.0)),
    (2.5, (4.0, 3.0, 2.0)),
    (1.0, (1.0, 0.9, 0.8, 0.7, 0.6)),
    (0.5, (0.5, 0.4, 0.3)),
)
TABLE2: tuple[tuple[float, tuple[float, ...]], ...] = (  # focal length (mm), velocities (deg/s)
    (19.9, (2, 4, 5, 6, 8, 10, 14, 16, 18, 22, 26, 30, 32)),
    (39.8, (2, 4, 5, 6, 8, 10, 12, 14, 16)),
    (60.6, (2, 4, 5, 6, 8, 10)),
    (80.5, (2, 3, 4, 5, 6, 7, 8)),
    (100.8, (1, 2, 3, 4, 5)),
)
# A sinusoid run lasts at least this long: the fit skips the start transient (about 1 s)
# and needs a few cycles after it.
SINUSOID_MOTION_S = 8.0


class PlanError(ValueError):
    """A plan file that cannot be read, or a run in it that makes no sense."""


@dataclass(frozen=True, slots=True)
class RunStep:
    """One run of a plan: the target robot's motion parameters and the focal length."""

    name: str
    params: dict[str, str]
    focal_mm: float
    law: str | None = None  # the head's control law for the run (None: the one it runs)
    # The zoom controller's margin when it zooms during the run (None: the zoom stays at
    # focal_mm, where an auto-zoomed run starts).
    zoom_margin: float | None = None

    @property
    def kind(self) -> str:
        return self.params["kind"]

    @property
    def experiment(self) -> dict[str, str]:
        """What the run's session records of it."""
        return {**self.params, "focal_mm": repr(self.focal_mm),
                **({"law": self.law} if self.law is not None else {}),
                **({"zoom": "auto", "zoom_margin": repr(self.zoom_margin)}
                   if self.zoom_margin is not None else {})}


def run_name(params: dict[str, str], focal_mm: float, suffix: str = "") -> str:
    """A run's name (and its session's): the motion and the focal length."""
    def g(name: str) -> str:
        return "_".join(f"{float(v):g}" for v in params[name].split(","))

    motion = {
        "sinusoid": lambda: f"{g('amplitude_deg')}deg-{g('period_s')}s",
        "ramp": lambda: f"{g('velocity_dps')}dps",
        "steps": lambda: f"{g('amplitudes_deg')}deg-{g('period_s')}s",
        "chirp": lambda: f"{g('amplitude_deg')}deg-{g('f0_hz')}-{g('f1_hz')}hz-{g('duration_s')}s",
        "ramps": lambda: f"{g('velocities_dps')}dps",
        "manoeuvre": lambda: f"{params['seed']}-{g('amplitude_deg')}deg-{g('duration_s')}s",
    }[params["kind"]]()
    return f"{params['kind']}-{motion}-{focal_mm:g}mm{suffix}"


def run_of(params: dict[str, str], focal_mm: float, law: str | None = None,
           zoom_margin: float | None = None) -> RunStep:
    """The run a user asked for (`fixlab run`): these motion parameters at this zoom, under
    `law` (None: the head's own), zoomed by the zoom controller with `zoom_margin` (None:
    the zoom stays)."""
    suffix = "" if zoom_margin is None else "-autozoom"
    return RunStep(run_name(params, focal_mm, suffix), dict(params), focal_mm, law,
                   zoom_margin)


# --- one run as a plan of typed steps, which either engine carries out --------------------
# (the live one over Zenoh, services.experiment; the virtual one, services.virtual)

@dataclass(frozen=True, slots=True)
class SetLaw:
    """Have the head controller run this control law (head/law)."""

    law: str


@dataclass(frozen=True, slots=True)
class SetZoom:
    """Zoom through the head controller and wait for a field at the new focal length."""

    focal_mm: float


@dataclass(frozen=True, slots=True)
class RequireInView:
    """Refuse the run unless vision sees the target within `within_s`: a run begun out of
    view measures no tracking, or tracking found mid-motion (a head turning home)."""

    within_s: float = 2.0


@dataclass(frozen=True, slots=True)
class AutoZoom:
    """Have the zoom controller zoom from `focal_mm` with `margin` once the motion proper
    begins (the robot's move to its start point is not the motion to estimate), or stop
    it (None: the zoom stays where it is)."""

    margin: float | None
    focal_mm: float = 0.0


@dataclass(frozen=True, slots=True)
class Settle:
    """Let the loop run this long at the new zoom before anything is recorded."""

    duration_s: float


@dataclass(frozen=True, slots=True)
class OpenSession:
    """Start the recorder's session for the run."""

    name: str
    experiment: dict[str, str]
    frames: int = 0


@dataclass(frozen=True, slots=True)
class StartMotion:
    """Ask the target robot for the motion (refused, or its MotionPlan)."""

    params: dict[str, str]


@dataclass(frozen=True, slots=True)
class AwaitMotionEnd:
    """Follow the motion until the robot says it ended; then judge what it measured."""


@dataclass(frozen=True, slots=True)
class CloseSession:
    """End the run's session with the outcome the engine decided (an engine closes an open
    session this way whatever happened, marked failed, refused or aborted)."""


PlanStep = (SetLaw | SetZoom | RequireInView | AutoZoom | Settle | OpenSession | StartMotion
            | AwaitMotionEnd | CloseSession)
SETTLE_S = 0.5


def run_plan(run: RunStep, *, record: bool = True, frames: int = 0,
             settle_s: float = SETTLE_S) -> Iterator[PlanStep]:
    """One run, start to finish: (law,) zoom, target in view, settle, record, move,
    follow, close."""
    if run.law is not None:
        yield SetLaw(run.law)
    yield SetZoom(run.focal_mm)
    yield RequireInView()
    yield Settle(settle_s)
    if record:
        yield OpenSession(run.name, run.experiment, frames)
    yield StartMotion(run.params)
    if run.zoom_margin is not None:
        yield AutoZoom(run.zoom_margin, run.focal_mm)
    yield AwaitMotionEnd()
    if run.zoom_margin is not None:
        yield AutoZoom(None)
    if record:
        yield CloseSession()


@dataclass(frozen=True, slots=True)
class Followed:
    """What an engine saw of a motion it followed to its end: what it measured, the robot's
    word that the motion ended (None: none came in time), and the engine's own checks of
    the lab during the motion (services.outcome)."""

    result: RunResult
    ended: MotionStatus | None
    observed: list[Problem]


class Engine(Protocol):
    """What an engine does for each step of a run's plan: the live one over Zenoh
    (services.experiment), the virtual one on its time line (services.virtual). A step the
    lab refuses raises RunError(refused=True); one that fails, RunError."""

    @property
    def keys(self) -> Keys:
        """The lab's keys (a session counts its messages and gaps by key)."""

    def set_law(self, law: str) -> None:
        """Have the head run this control law."""

    def set_zoom(self, focal_mm: float) -> None:
        """Zoom, and wait for a field at the new focal length."""

    def target_in_view(self, within_s: float) -> bool:
        """Wait up to `within_s` for vision to see the target: whether it does."""

    def pan_and_target(self) -> tuple[float, float] | None:
        """Where the pan and the target are now, in deg, by the world's truth (None: not
        known)."""

    def settle(self, duration_s: float) -> None:
        """Let the loop run this long."""

    def auto_zoom(self, margin: float | None, focal_mm: float, hold_s: float = 0.0) -> None:
        """Start the zoom controller from `focal_mm` with `margin`, holding that focal
        length for `hold_s` first, or stop it (None)."""

    def open_session(self, step: OpenSession) -> None:
        """Start the run's session (or say why the run is not recorded)."""

    def start_motion(self, params: dict[str, str]) -> MotionPlan:
        """Ask the target robot for the motion: its plan."""

    def follow(self, plan: MotionPlan, focal_mm: float) -> Followed:
        """Follow the motion until the robot says it ended (or it is overdue)."""

    def close_session(self, outcome: str, reason: str) -> SessionInfo | str | None:
        """End the run's session if one is open: its SessionInfo, why it could not be
        closed, or None (none open). `outcome` is how the session ends: completed, failed
        or aborted."""


def carry_out(plan: Iterable[PlanStep], engine: Engine) -> RunResult:
    """Interpret a run's plan with an engine, and judge the run at AwaitMotionEnd
    (services.outcome.judge): the run that went to its end, completed or failed. A session
    still open is closed whatever happened, with the run's outcome; a run whose session did
    not end as it was closed, or whose data streams have gaps (services.outcome
    .session_problems), failed; what became of the session is noted after the reason.
    RunError when the run could not start or failed on the way (`refused` when the lab
    refused it), KeyboardInterrupt when interrupted (then "aborted")."""
    outcome, reason = "failed", ""
    result: RunResult | None = None
    failure: RunError | None = None
    zooming = False  # the zoom controller is on: it is stopped whatever happens
    motion: MotionPlan | None = None
    try:
        for step in plan:
            if isinstance(step, SetLaw):
                engine.set_law(step.law)
            elif isinstance(step, SetZoom):
                engine.set_zoom(step.focal_mm)
                focal_mm = step.focal_mm
            elif isinstance(step, RequireInView):
                if not engine.target_in_view(step.within_s):
                    pointing = engine.pan_and_target()
                    where = "" if pointing is None else (
                        f" (pan at {pointing[0]:.1f} deg, target at {pointing[1]:.1f} deg)")
                    raise RunError(f"refused: the target is not in view{where}: the vision "
                                   "server reports it lost, so the run would measure no "
                                   "tracking", 2, refused=True)
            elif isinstance(step, Settle):
                engine.settle(step.duration_s)
            elif isinstance(step, AutoZoom):
                # (held until the motion proper begins, when the motion was asked for first)
                engine.auto_zoom(step.margin, step.focal_mm,
                                 motion.motion_start_s if motion is not None else 0.0)
                zooming = step.margin is not None
            elif isinstance(step, OpenSession):
                engine.open_session(step)
            elif isinstance(step, StartMotion):
                motion = engine.start_motion(step.params)
            elif isinstance(step, AwaitMotionEnd):
                assert motion is not None, "a plan starts its motion before following it"
                followed = engine.follow(motion, focal_mm)
                problems = judge(followed.result.summary.acquired, followed.ended,
                                 followed.observed)
                outcome, reason = (("failed", describe(problems)) if problems
                                   else ("completed", ""))
                result = dataclasses.replace(followed.result, outcome=outcome, reason=reason,
                                             problems=tuple(problems))
            elif isinstance(step, CloseSession):
                result = _close(engine, outcome, reason, result, None)
    except RunError as exc:
        outcome, reason, failure = ("refused" if exc.refused else "failed"), str(exc), exc
        raise
    except KeyboardInterrupt:
        outcome, reason = "aborted", "interrupted (Ctrl-C)"
        raise
    finally:
        if zooming:
            engine.auto_zoom(None, 0.0)
        result = _close(engine, outcome, reason, result, failure)
    assert result is not None, "a plan ends with AwaitMotionEnd"
    return result


def _close(engine: Engine, outcome: str, reason: str, result: RunResult | None,
           failure: RunError | None) -> RunResult | None:
    # A refused run's session is kept, marked failed with the refusal (the recorder ends a
    # session completed, failed or aborted).
    closed_as = "failed" if outcome == "refused" else outcome
    closed = engine.close_session(closed_as, reason)
    if closed is None:
        return result
    if isinstance(closed, str):
        if outcome == "completed":  # the run measured, but its record is lost
            raise RunError(f"the recording was lost: {closed}", 1, result)
        note: str | None = closed
    else:
        if result is not None:
            result = _judge_session(result, closed, engine.keys, closed_as)
        if failure is not None and failure.result is not None:
            failure.result = dataclasses.replace(failure.result, session=closed)
        note = f"session {closed.name} marked {closed.state}" if outcome != "completed" else None
    if note is not None and failure is not None:
        failure.notes.append(note)
    elif note is not None and result is not None:
        result = dataclasses.replace(result, notes=(*result.notes, note))
    return result


def _judge_session(result: RunResult, closed: SessionInfo, keys: Keys, closed_as: str
                   ) -> RunResult:
    """The run with its session as the recorder closed it: failed, with the session's
    problems after its own, when the session did not record what the run claims (the
    recorder may end a session failed itself, a write that failed, after the motion was
    judged; its gaps are known only once it is closed)."""
    result = dataclasses.replace(result, session=closed)
    problems = session_problems(closed, keys, closed_as=closed_as)
    if not problems:
        return result
    every = [*result.problems, *problems]
    return dataclasses.replace(result, outcome="failed", reason=describe(every),
                               problems=tuple(every))


def sinusoid_cycles(period_s: float) -> int:
    return max(3, math.ceil(SINUSOID_MOTION_S / period_s))


def sinusoid(amplitude_deg: float, period_s: float, *, focal_mm: float = SINUSOID_FOCAL_MM,
             cycles: int | None = None, suffix: str = "") -> RunStep:
    cycles = cycles or sinusoid_cycles(period_s)
    params = {"kind": "sinusoid", "amplitude_deg": repr(float(amplitude_deg)),
              "period_s": repr(float(period_s)), "cycles": str(cycles)}
    return RunStep(run_name(params, focal_mm, suffix), params, focal_mm)


def ramp(velocity_dps: float, focal_mm: float, *, arc_deg: float = 20.0, suffix: str = ""
         ) -> RunStep:
    params = {"kind": "ramp", "velocity_dps": repr(float(velocity_dps)),
              "arc_deg": repr(float(arc_deg))}
    return RunStep(run_name(params, focal_mm, suffix), params, focal_mm)


def changing(kind: str, values: dict[str, Any], *, focal_mm: float = SINUSOID_FOCAL_MM,
             suffix: str = "") -> RunStep:
    """A run of a motion that changes during the run (steps, chirp, ramps, manoeuvre), its
    parameters as numbers (a sequence as a list)."""
    def text(value: Any) -> str:
        if isinstance(value, list):
            return ",".join(repr(float(v)) for v in value)
        return str(value) if isinstance(value, int) and not isinstance(value, bool) else repr(
            float(value))

    whole_numbers = {"seed", "cycles"}
    params = {"kind": kind, **{name: str(int(v)) if name in whole_numbers else text(v)
                               for name, v in sorted(values.items())}}
    return RunStep(run_name(params, focal_mm, suffix), params, focal_mm)


def estimated_lab_s(params: dict[str, str]) -> float:
    """About how long a run takes in the lab: the motion, plus positioning and settling
    (for a progress display's ETA)."""
    kind = params["kind"]
    arc = float(params.get("arc_deg", "20"))
    if kind == "sinusoid":
        return float(params.get("cycles", "4")) * float(params["period_s"]) + 4.0
    if kind == "ramp":
        return 2.0 * arc / float(params["velocity_dps"]) + 5.0
    if kind == "steps":  # each amplitude's cycles, and one cycle for each change
        count, cycles = len(params["amplitudes_deg"].split(",")), int(params.get("cycles", "4"))
        return (count * (cycles + 1) - 1) * float(params["period_s"]) + 4.0
    if kind == "ramps":
        return sum(arc / float(v) for v in params["velocities_dps"].split(",")) + 5.0
    return float(params["duration_s"]) + 4.0  # chirp, manoeuvre


def table1() -> Iterator[RunStep]:
    """The paper's Table 1: sinusoids at 24.5 mm."""
    for amplitude, periods in TABLE1:
        for period in periods:
            yield sinusoid(amplitude, period)


def table2() -> Iterator[RunStep]:
    """The paper's Table 2: 20 deg ramps forward and back at five focal lengths."""
    for focal, velocities in TABLE2:
        for velocity in velocities:
            yield ramp(velocity, focal)


_RUN_KEYS = {"kind", "focal_mm", "repeat", "zoom", "zoom_margin"}  # every kind's
_KEYS = {"sinusoid": _RUN_KEYS | {"amplitude_deg", "period_s", "cycles"},
         "ramp": _RUN_KEYS | {"velocity_dps", "arc_deg"},
         "steps": _RUN_KEYS | {"amplitudes_deg", "period_s", "cycles"},
         "chirp": _RUN_KEYS | {"amplitude_deg", "f0_hz", "f1_hz", "duration_s"},
         "ramps": _RUN_KEYS | {"velocities_dps", "arc_deg"},
         "manoeuvre": _RUN_KEYS | {"seed", "duration_s", "amplitude_deg"}}
_NEEDED = {"sinusoid": ("amplitude_deg", "period_s"), "ramp": ("velocity_dps",),
           "steps": ("amplitudes_deg", "period_s"),
           "chirp": ("amplitude_deg", "f0_hz", "f1_hz", "duration_s"),
           "ramps": ("velocities_dps",), "manoeuvre": ("seed", "duration_s", "amplitude_deg")}
_SEQUENCES = {"amplitudes_deg", "velocities_dps"}  # one motion's list of values


def _choices(name: str, value: Any, where: str) -> list[Any]:
    """The values a key takes, one per run (a sequence key: a list, or a list of lists)."""
    if name in _SEQUENCES:
        if not isinstance(value, list) or not value:
            raise PlanError(f"{where}: {name} must be a list of numbers (or of lists)")
        choices = value if all(isinstance(v, list) for v in value) else [value]
        for sequence in choices:
            if not sequence:
                raise PlanError(f"{where}: {name} must not be empty")
            for v in sequence:
                _check_number(name, v, where)
        return choices
    choices = value if isinstance(value, list) else [value]
    for v in choices:
        if name == "seed":
            if isinstance(v, bool) or not isinstance(v, int) or v < 0:
                raise PlanError(f"{where}: seed must be whole numbers >= 0, not {v!r}")
        else:
            _check_number(name, v, where)
    return choices


def _check_number(name: str, v: Any, where: str) -> None:
    if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v) or v <= 0:
        raise PlanError(f"{where}: {name} must be positive numbers, not {v!r}")


def _expand(table: dict[str, Any], where: str) -> Iterator[RunStep]:
    kind = table.get("kind")
    if kind not in _KEYS:
        raise PlanError(f"{where}: kind must be one of {', '.join(_KEYS)}, not {kind!r}")
    unknown = sorted(set(table) - _KEYS[kind])
    if unknown:
        raise PlanError(f"{where}: unknown key {unknown[0]!r} for a {kind} (it takes "
                        f"{', '.join(sorted(_KEYS[kind]))})")
    for name in _NEEDED[kind]:
        if name not in table:
            raise PlanError(f"{where}: a {kind} needs {name}")
    repeat = table.get("repeat", 1)
    if not isinstance(repeat, int) or repeat < 1:
        raise PlanError(f"{where}: repeat must be a whole number >= 1")
    zoom, margin = table.get("zoom", "fixed"), table.get("zoom_margin", 0.7)
    if zoom not in ("fixed", "auto"):
        raise PlanError(f"{where}: zoom must be \"fixed\" or \"auto\", not {zoom!r}")
    if isinstance(margin, bool) or not isinstance(margin, int | float) or not 0 < margin <= 1:
        raise PlanError(f"{where}: zoom_margin must be a number in (0, 1], not {margin!r}")
    for step in _expand_motions(kind, table, repeat, where):
        yield step if zoom == "fixed" else dataclasses.replace(
            step, name=step.name + "-autozoom", zoom_margin=float(margin))


def _expand_motions(kind: str, table: dict[str, Any], repeat: int, where: str
                    ) -> Iterator[RunStep]:
    names = sorted(set(table) - {"kind", "repeat", "zoom", "zoom_margin"})
    lists = [_choices(name, table[name], where) for name in names]
    for combination in itertools.product(*lists):
        values: dict[str, Any] = dict(zip(names, combination, strict=True))
        focal_mm = values.pop("focal_mm", SINUSOID_FOCAL_MM)
        for n in range(repeat):
            suffix = f"-r{n + 1}" if repeat > 1 else ""
            if kind == "sinusoid":
                cycles = values.get("cycles")
                yield sinusoid(values["amplitude_deg"], values["period_s"], focal_mm=focal_mm,
                               cycles=int(cycles) if cycles else None, suffix=suffix)
            elif kind == "ramp":
                yield ramp(values["velocity_dps"], focal_mm,
                           arc_deg=values.get("arc_deg", 20.0), suffix=suffix)
            else:
                yield changing(kind, values, focal_mm=focal_mm, suffix=suffix)


def from_toml(path: Path) -> list[RunStep]:
    try:
        raw = tomllib.loads(path.read_text(encoding="utf-8"))
    except OSError as exc:
        raise PlanError(f"cannot read plan {path}: {exc.strerror}") from exc
    except tomllib.TOMLDecodeError as exc:
        raise PlanError(f"plan {path}: {exc}") from exc
    tables = raw.get("run")
    if not isinstance(tables, list) or not tables or set(raw) - {"run"}:
        raise PlanError(f"plan {path}: expected one or more [[run]] tables and nothing else")
    steps = [step for i, table in enumerate(tables)
             for step in _expand(table, f"{path}, run {i + 1}")]
    return steps


def plan_named(name: str) -> list[RunStep]:
    """table1, table2, all (both), or a TOML plan file."""
    if name == "table1":
        return list(table1())
    if name == "table2":
        return list(table2())
    if name == "all":
        return [*table1(), *table2()]
    path = Path(name)
    if path.suffix == ".toml" or path.exists():
        return from_toml(path)
    raise PlanError(f"no plan {name!r}: give table1, table2, all, or a .toml plan file")
