"""Whether a run measured what it claims: the checks that decide a run's outcome.

fixlab is a measuring instrument, so a run whose loop did not do what the run claims (the
target never acquired, the world behind real time or dropping fields, the recording lost or
closed by someone else, the router gone) ends failed with its reason, never "completed".
Pure: each check takes what was observed and returns the problems it found, as sentences
for the user (an empty list: nothing wrong).
"""

from __future__ import annotations

from dataclasses import dataclass

from analysis.summary import RunSummary
from protocol.messages import SessionInfo, WorldStatus


@dataclass(frozen=True, slots=True, kw_only=True)
class RunLimits:
    """What a run's world must hold for the run to count. A world step that starts more
    than 50 ms late is a slip (world time jumps): one slip in the motion is a plant that
    stalled for a twentieth of a second, which no model of the loop describes. A dropped
    field is a visual error the head never got; a few in a hundred change nothing the
    identification can see, more do."""

    min_real_time_factor: float = 0.98
    max_slips: int = 0
    max_fields_dropped_fraction: float = 0.02
    # How old the world's newest status may be before a run (it comes once a second).
    status_max_age_s: float = 2.5


DEFAULT_LIMITS = RunLimits()


def world_ready_problems(status: WorldStatus | None, limits: RunLimits = DEFAULT_LIMITS
                         ) -> list[str]:
    """Why the world cannot start a run now (its newest status)."""
    if status is None:
        return ["the world sends no status on world/status (is it an older world service?)"]
    if status.window_real_time_factor < limits.min_real_time_factor:
        return [f"the world is behind real time: real-time factor "
                f"{status.window_real_time_factor:.3f} over the last {status.window_s:.1f} s "
                f"(at least {limits.min_real_time_factor:g} needed; renderer "
                f"{status.renderer}, {status.render_ms_p50:.1f} ms a field)"]
    return []


def world_run_problems(first: WorldStatus | None, last: WorldStatus | None,
                       limits: RunLimits = DEFAULT_LIMITS) -> list[str]:
    """What went wrong in the world between two of its status messages (the first after
    the motion began and the last after it ended)."""
    if first is None or last is None or last.steps <= first.steps:
        return ["the world sent no status during the run: its timing is unknown"]
    problems = []
    wall_s = last.stamp_s - first.stamp_s
    factor = (last.sim_time_s - first.sim_time_s) / wall_s if wall_s > 0 else 0.0
    if factor < limits.min_real_time_factor:
        problems.append(f"the world fell behind real time: real-time factor {factor:.3f} "
                        f"during the run (at least {limits.min_real_time_factor:g} needed)")
    slips = last.slips - first.slips
    if slips > limits.max_slips:
        problems.append(f"the world's physics slipped {slips} times during the run (a step "
                        "more than 50 ms late: world time jumped)")
    fields = last.fields - first.fields
    dropped = last.fields_dropped - first.fields_dropped
    if fields + dropped > 0 and dropped / (fields + dropped) > limits.max_fields_dropped_fraction:
        problems.append(f"the world dropped {dropped} of {fields + dropped} camera fields "
                        f"during the run ({100 * dropped / (fields + dropped):.1f} %, at most "
                        f"{100 * limits.max_fields_dropped_fraction:g} % allowed)")
    return problems



# The head record comes at 565 Hz: a run whose head was not tracking within the first few
# records of the motion never had the target when the motion began.
ACQUIRED_WITHIN_S = 0.01


def tracking_at_motion_start(summary: RunSummary) -> bool:
    """Whether the head had the target when the motion began (from its record)."""
    return not (summary.lost and summary.lost_at_s is not None
                and summary.lost_at_s <= ACQUIRED_WITHIN_S)


def acquisition_problems(tracking_at_start: bool) -> list[str]:
    """A run whose head was not tracking when the motion began measured no tracking."""
    if not tracking_at_start:
        return ["the target was never acquired: the head was not tracking when the motion "
                "began, so the run measured no tracking"]
    return []


def recording_problems(name: str, ended: SessionInfo | None, *, recorder_alive: bool
                       ) -> list[str]:
    """Whether the run's session `name` was still recording when the run ended: `ended` is
    the recorder's word that it ended (recorder/status), if one came."""
    if ended is not None:
        why = f": {ended.reason}" if ended.reason else ""
        return [f"the recording ended before the run did: session {name} was closed "
                f"{ended.state}{why}"]
    if not recorder_alive:
        return [f"the recorder stopped during the run: session {name} is lost or unclosed "
                "(`fixlab repair` may recover it)"]
    return []
