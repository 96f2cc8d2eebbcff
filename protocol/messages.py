"""Message types, each defined once, with units in field names.

fixlab uses msgspec Structs: typed, validated on decode, fast, and a JSON Schema can be
derived from each type (`protocol.codec.json_schema`), which the recorder embeds in MCAP.
Every message carries its sender's clock stamp (`stamp_s`) and a per-channel sequence
number (`seq`).
"""

from __future__ import annotations

import math
from typing import Final, Literal

import msgspec

from protocol.paper import PAPER


class Message(msgspec.Struct, frozen=True, kw_only=True, forbid_unknown_fields=True):
    """Base of every message: the sender's clock stamp and a per-channel sequence number."""

    stamp_s: float
    seq: int


# --- streams (published) ---------------------------------------------------------------


class TruthSample(Message, frozen=True, kw_only=True):
    """Ground truth from the world, for tests and validation only (world clock): the target
    plate's true angle and radius about the pan axis, and the pan angle."""

    target_deg: float
    pan_deg: float
    radius_m: float = 0.0


class HeadRecord(Message, frozen=True, kw_only=True):
    """The paper's 565 Hz data record, kept by the head controller on its own clock: the pan
    angle read now, the latest visual error (and how long ago, on the head's clock, it
    arrived), and the command sent (increment_deg, see PanCommand; 0 while holding)."""

    pan_deg: float
    visual_error_deg: float
    visual_error_age_s: float
    increment_deg: float
    tracking: bool  # False while holding: no fresh visual error, or the target is lost


class VisionError(Message, frozen=True, kw_only=True):
    """One visual error per camera field (vision clock). `exposure_s` is when the field's
    exposure began, as the vision server's frame grabber saw it; the error is published
    when the configured pipeline latency has passed since then (`stamp_s`). Positive: the
    target is left of centre, so the camera must pan positively."""

    visual_error_deg: float
    score: float
    lost: bool
    exposure_s: float
    processing_s: float  # measured time to find the target in this field
    field_seq: int  # the world's sequence number of the field
    focal_mm: float
    u_px: float  # where the target's centre was found (column)


class EncoderSample(Message, frozen=True, kw_only=True):
    """The pan axis encoder, read by the world at 565 Hz (world clock)."""

    pan_deg: float


class PanCommand(Message, frozen=True, kw_only=True):
    """The head controller's command to the pan axis: a position increment in degrees
    (K_C x visual error, the paper's control output), which the motor turns into an axis
    velocity of K_A x increment_deg deg/s through its first-order lag."""

    increment_deg: float


class ZoomCommand(Message, frozen=True, kw_only=True):
    """Set the lens's focal length."""

    focal_mm: float


class ArcSetpoint(Message, frozen=True, kw_only=True):
    """Where the target arm should hold the target: an angle on an arc about the pan axis,
    and how fast along it (so the arm's drives can feed the velocity forward)."""

    arc_deg: float
    radius_m: float
    velocity_dps: float = 0.0


class CameraField(Message, frozen=True, kw_only=True):
    """Metadata of one camera field. On the wire the payload is the raw mono8 image
    (height_px rows of width_px bytes) and this struct, as JSON, is the attachment.
    `stamp_s` is the end of the exposure; all times are on the world's clock."""

    exposure_start_s: float
    exposure_end_s: float
    width_px: int
    height_px: int
    focal_mm: float
    renderer: str
    sub_steps: int
    readout_s: float  # from the end of the exposure to the field's publication


class WorldEvent(Message, frozen=True, kw_only=True):
    """Something the world wants said: a refused command, a dead-man stop, a dropped field."""

    kind: str  # "refused", "dead_man", "resumed", "field_dropped", "pan_stop"
    detail: str


class Durations(msgspec.Struct, frozen=True, kw_only=True):
    """Durations (a loop's periods, a hop's latencies) counted since the sender started, in
    bins 1 % wide: bin i > 0 holds (1 us x 1.01**(i-1), 1 us x 1.01**i]; bin 0 everything up to
    1 us (and below 0: clocks that do not relate). Cumulative, so that what happened between
    two statuses is their difference (services/timing.py reads them)."""

    counts: dict[int, int] = msgspec.field(default_factory=dict)


class ClockSetting(msgspec.Struct, frozen=True, kw_only=True):
    """A service's clock as configured: a hop from one clock to another is a latency only
    where both are the same (by default every offset and drift is 0)."""

    offset_s: float = 0.0
    drift_ppm: float = 0.0


class WorldStatus(Message, frozen=True, kw_only=True):
    """The world's health, once a second (world clock): whether it holds real time and the
    field rate, so that a run can fail when the world did not do what the run claims.
    Counts are since the world started; `window_*` cover the last second."""

    renderer: str  # which renderer draws the fields ("projection", "sapien")
    renderer_reason: str  # why that one (measured cost at start-up, or the configuration)
    render_ms_p50: float  # measured cost of one field (all its sub-steps), median
    real_time_factor: float  # simulated over wall time, since the world started
    window_real_time_factor: float  # the same over the last window
    window_s: float
    sim_time_s: float  # the world's simulated time (steps x 1/565 s)
    steps: int
    slips: int  # times the physics loop fell more than 50 ms behind and resumed from now
    fields: int
    fields_dropped: int
    pan_saturated_steps: int = 0  # physics steps in which a pan motor limit held the pan back
    step_late_ms_p99: float  # how late steps started against their slot, last window
    # Since start: how late steps started, and each pan command's age when a step took it
    # (its stamp on the head's clock to the world's clock then).
    step_late: Durations = msgspec.field(default_factory=Durations)
    head_to_world: Durations = msgspec.field(default_factory=Durations)
    clock: ClockSetting = msgspec.field(default_factory=ClockSetting)
    # Since start: the commands the world refused, by kind (arc, pan, zoom; WorldEvent says
    # each): a run in which it refused any did not carry out what it planned.
    refused: dict[str, int] = msgspec.field(default_factory=dict)


class HeadStatus(Message, frozen=True, kw_only=True):
    """The head controller's timing once a second (head clock), counted since it started:
    its control loop's periods (monotonic clock), the cycles it missed (a whole period late),
    and each visual error's age when a cycle took it (its stamp on the vision clock to the
    head's clock then)."""

    period: Durations
    missed: int
    cycles: int
    vision_to_head: Durations
    clock: ClockSetting


class VisionStatus(Message, frozen=True, kw_only=True):
    """The vision server's timing once a second (vision clock), counted since it started:
    each camera field's age when it arrived (its publication on the world's clock, the end
    of exposure plus its stated readout, to the vision clock at arrival)."""

    fields: int
    world_to_vision: Durations
    clock: ClockSetting
    # Fields that came but gave no visual error (the matcher behind its queue, or a field
    # it could not use), and visual errors published more than vision.core.LATE_S late.
    skipped: int = 0
    late: int = 0


class Spread(msgspec.Struct, frozen=True, kw_only=True):
    """Percentiles of durations in a window (from Durations: within 1 %)."""

    count: int
    p50_ms: float
    p99_ms: float
    max_ms: float


class HopTiming(msgspec.Struct, frozen=True, kw_only=True):
    """One hop's latency from the sender's stamp to its receipt, in the run's motion.
    `clocks` says which clocks it compares; `comparable` is False where their offsets or
    drifts differ (then `latency` is None: the difference of two unrelated clocks is no
    latency)."""

    clocks: str
    comparable: bool
    latency: Spread | None


class SessionTiming(msgspec.Struct, frozen=True, kw_only=True):
    """The timing a run really had in its motion (the session's `fixlab.timing` record):
    the head's control loop, the world's physics loop, and the three hops of the loop.
    None where the service said nothing in the motion. `engine`: "live" or "virtual"."""

    engine: str
    head_period: Spread | None = None
    head_missed: int | None = None
    world_step_late: Spread | None = None
    world_slips: int | None = None
    real_time_factor: float | None = None
    fields: int | None = None
    fields_dropped: int | None = None
    # How long a pan motor limit held the pan back in the motion (the linear model, and
    # the bounds from it, describe a motor that never saturates).
    pan_saturated_s: float | None = None
    # Camera fields that reached vision in the motion, those it skipped (no visual error
    # from them) and its visual errors published late.
    vision_fields: int | None = None
    vision_skipped: int | None = None
    vision_late: int | None = None
    hops: dict[str, HopTiming] = msgspec.field(default_factory=dict)


class TargetPose(Message, frozen=True, kw_only=True):
    """The target robot's independent 50 Hz log of the target angle (robot clock)."""

    target_deg: float
    radius_m: float


class MotionPlan(Message, frozen=True, kw_only=True, omit_defaults=True):
    """A motion the target robot accepted (the reply to `target/motion`). Each kind fills
    its own parameters and leaves the others out (so sessions recorded before a field
    existed read the same): sinusoid (amplitude_deg, period_s, cycles), ramp (velocity_dps,
    arc_deg), and the kinds that change during the run (CHANGING_KINDS): steps
    (amplitudes_deg, period_s, cycles per amplitude), chirp (amplitude_deg, f0_hz, f1_hz,
    reference_s), ramps (velocities_dps, one leg of the arc each, arc_deg) and manoeuvre
    (seed, amplitude_deg, reference_s, frequencies_hz)."""

    kind: str  # one of MOTION_KINDS
    radius_m: float
    duration_s: float
    motion_start_s: float  # from the start: when the experiment motion begins (after moving
    motion_end_s: float  # to the start and settling) and when it ends
    # For a ramp, the stretches (from the start) where the target moves at constant velocity.
    cruise_s: list[tuple[float, float]] = msgspec.field(default_factory=list)
    peak_velocity_dps: float
    peak_acceleration_dps2: float
    amplitude_deg: float | None = None
    period_s: float | None = None
    cycles: int | None = None
    velocity_dps: float | None = None
    arc_deg: float | None = None
    amplitudes_deg: list[float] | None = None  # steps: in turn
    velocities_dps: list[float] | None = None  # ramps: one per leg
    f0_hz: float | None = None  # chirp: from f0 to f1
    f1_hz: float | None = None
    # chirp and manoeuvre: the motion's length (a chirp's rounded to whole cycles)
    reference_s: float | None = None
    seed: int | None = None  # manoeuvre: its seed, and the frequencies it drew
    frequencies_hz: list[float] | None = None


# The target robot's kinds of motion; the changing ones have no single frequency or
# velocity to fit a gain, phase or steady error to.
MOTION_KINDS: Final = ("sinusoid", "ramp", "steps", "chirp", "ramps", "manoeuvre")
CHANGING_KINDS: Final = ("steps", "chirp", "ramps", "manoeuvre")


class MotionStatus(Message, frozen=True, kw_only=True, omit_defaults=True):
    """The target robot says when a motion starts (with its plan) and ends (robot clock)."""

    state: str  # "started", "aborting", "finished", "aborted"
    kind: str
    detail: str
    plan: MotionPlan | None = None
    # At its end: how long the robot's control loop fell behind real time in the motion
    # and gave up catching up (its trajectory, stepped a cycle at a time, ran that late).
    stalled_s: float = 0.0


class HeadEvent(Message, frozen=True, kw_only=True):
    """The head controller says when it stops or resumes commanding, and why."""

    kind: str  # "holding", "tracking", "zoom"
    detail: str


# --- the model and the analysis replies ------------------------------------------------


# The pan motor's limits (not in the paper, which leaves the motors' saturation as future
# work): chosen so that none of the paper's Tables 1 and 2 saturates, while larger motions
# within the lens's range do: at 19.9-39.8 mm the motor binds before the field of view
# (its velocity below about 1.2 Hz, its acceleration above), at 100.8 mm the field of view
# binds first (README, "The pan motor's limits"; analysis/saturation.py).
PAN_MAX_VELOCITY_DPS: Final = 60.0
PAN_MAX_ACCELERATION_DPS2: Final = 600.0


class FixationModel(msgspec.Struct, frozen=True, kw_only=True, forbid_unknown_fields=True):
    """Parameters of the paper's closed-loop model (section 4.1) and discrete model (5.1).

    The defaults are the paper's (protocol/paper.py): K_V = 0.9, K_C = 0.2, T_A = 0.025 s,
    K_A = 55, T_V = 50 ms, field rate 59.94 Hz, and the discrete model's loop gain K = 0.2
    (the value the paper uses in sections 5.2-5.4).
    """

    K_V: float = PAPER.K_V
    K_C: float = PAPER.K_C
    K_A: float = PAPER.K_A
    T_A_s: float = PAPER.T_A_s
    T_V_s: float = PAPER.T_V_s
    field_rate_hz: float = PAPER.field_rate_hz
    discrete_gain: float = PAPER.discrete_gain
    # The pan motor's limits (what the analysis believes of the plant's; the saturation
    # bound, analysis/saturation.py).
    pan_max_velocity_dps: float = PAN_MAX_VELOCITY_DPS
    pan_max_acceleration_dps2: float = PAN_MAX_ACCELERATION_DPS2
    source: str = "paper defaults (Cahn von Seelen & Bajcsy 1997, sections 4.1 and 5.1)"


class Optics(msgspec.Struct, frozen=True, kw_only=True, forbid_unknown_fields=True):
    """The camera's sensor and zoom lens. Not in the paper: a documented choice.

    A 1/2-inch CCD (6.4 mm x 4.8 mm) read as 640 x 480 pixels (10 um square pixels), behind a
    10:1 zoom lens of 12.5-125 mm, which covers the paper's 19.9-100.8 mm.
    """

    sensor_width_mm: float = 6.4
    sensor_height_mm: float = 4.8
    width_px: int = 640
    height_px: int = 480
    focal_min_mm: float = 12.5
    focal_max_mm: float = 125.0

    @property
    def lens_range(self) -> str:
        return f"[{self.focal_min_mm:g}, {self.focal_max_mm:g}] mm"

    def lens_problem(self, focal_mm: float) -> str | None:
        """Why the lens cannot be set to `focal_mm` (not a number, or beyond its range), or
        None: the one focal-range check, for every service and command."""
        if math.isfinite(focal_mm) and self.focal_min_mm <= focal_mm <= self.focal_max_mm:
            return None
        return (f"focal_mm={focal_mm:g} is outside the lens's "
                f"{self.focal_min_mm:g}-{self.focal_max_mm:g} mm")


class ModelReply(Message, frozen=True, kw_only=True):
    """Answer of `analysis/model`: the model in use and the optics it is applied to."""

    model: FixationModel
    optics: Optics
    low_frequency_delay_s: float
    critical_gain: float
    stability_gain: float


class BoundsReply(Message, frozen=True, kw_only=True, omit_defaults=True):
    """Answer of `analysis/bounds`: what is trackable at one focal length.

    Sinusoid queries fill `freq_hz`, `gain`, `phase_deg`, `error_per_amplitude` and
    `max_amplitude_deg`; constant-velocity queries fill `velocity_dps`, `max_velocity_dps`,
    `predicted_error_deg` and `trackable` (for the predictive law, whose steady error is all
    but zero, the largest error: the ramp's start, analysis/predictive.py ramp_bound).
    Those maxima are the field of view's; the pan motor's own (analysis/saturation.py, the
    proportional law) are `motor_max_amplitude_deg` / `motor_max_velocity_dps`, and
    `binding` says which is the smaller: "field of view", "motor velocity" or "motor
    acceleration" (for the predictive law the motor's are not derived, and it is "").
    """

    motion: str  # "sinusoid" or "ramp"
    focal_mm: float
    fov_deg: float
    margin: float
    limit_deg: float  # margin x half the field of view
    model: FixationModel
    law: str = ""  # the control law the answer is for: "p" or "predictive" ("": not said)
    freq_hz: float | None = None
    gain: float | None = None
    phase_deg: float | None = None
    error_per_amplitude: float | None = None
    max_amplitude_deg: float | None = None
    velocity_dps: float | None = None
    max_velocity_dps: float | None = None
    predicted_error_deg: float | None = None
    trackable: bool | None = None
    motor_max_amplitude_deg: float | None = None
    motor_max_velocity_dps: float | None = None
    binding: str = ""


class ZoomReply(Message, frozen=True, kw_only=True, omit_defaults=True):
    """Answer of `analysis/zoom`: the longest focal length that keeps a motion in view.
    `binding` says what limits it: "field of view", "lens" (its longest focal length), or
    "motor": the motion is beyond what the pan motor follows within its limits (with
    `motor_max_amplitude_deg` / `motor_max_velocity_dps`), so no focal length makes the
    linear prediction hold ("" for the predictive law, whose motor bound is not derived)."""

    motion: str  # "sinusoid" or "ramp"
    focal_mm: float
    fov_deg: float
    margin: float
    predicted_error_deg: float
    limit_deg: float
    lens_limited: bool  # True when the lens's longest focal length is the limit, not the motion
    model: FixationModel
    law: str = ""  # the control law the answer is for: "p" or "predictive" ("": not said)
    amplitude_deg: float | None = None
    freq_hz: float | None = None
    velocity_dps: float | None = None
    motor_max_amplitude_deg: float | None = None
    motor_max_velocity_dps: float | None = None
    binding: str = ""


class ZoomControlStatus(Message, frozen=True, kw_only=True, omit_defaults=True):
    """The zoom controller's decision (zoom/status, ten times a second while active; also
    the reply to zoom/auto): the motion it estimated over its window, the focal length that
    motion allows (`goal_focal_mm`), the one in use, how many zooms it commanded, and how
    many the head refused or did not answer since the run asked (`failed`; `failure`: the
    newest one's reason)."""

    active: bool
    margin: float
    focal_mm: float
    zooms: int
    goal_focal_mm: float | None = None
    amplitude_deg: float | None = None
    freq_hz: float | None = None
    velocity_dps: float | None = None
    seen_error_deg: float | None = None
    failed: int = 0
    failure: str | None = None


class RecordEnvelope(msgspec.Struct, frozen=True, kw_only=True, omit_defaults=True):
    """What the recorder keeps beside each recorded message (on the channel
    `fixlab-recorder/envelope/<key>`, in EnvelopeBatch records, in the same order): the
    sender's stamp and sequence number, the recorder's receive time, Zenoh's HLC timestamp,
    and the Zenoh attachment (base64), which camera fields carry their metadata in."""

    received_s: float  # recorder clock
    hlc: str | None = None
    sender_stamp_s: float | None = None
    sender_seq: int | None = None
    attachment_b64: str | None = None


class EnvelopeBatch(msgspec.Struct, frozen=True, kw_only=True):
    """The envelopes of a channel's messages since the previous batch, in their order (the
    recorder writes one batch per channel each time it hands a chunk to the disk)."""

    envelopes: list[RecordEnvelope]


class SessionInfo(msgspec.Struct, frozen=True, kw_only=True, omit_defaults=True):
    """One recorded session, as the recorder lists it."""

    name: str
    path: str
    experiment: dict[str, str]
    started_at: str  # wall-clock ISO 8601, for people
    state: str  # "recording", "completed", "failed", "aborted", "truncated", "unclosed"
    duration_s: float = 0.0
    reason: str = ""
    message_counts: dict[str, int] = msgspec.field(default_factory=dict)
    gaps: dict[str, int] = msgspec.field(default_factory=dict)
    # Sequence jumps too large to be lost messages (a restarted or forged sender), per key.
    seq_resets: dict[str, int] = msgspec.field(default_factory=dict)
    frames: int = 0  # 0 none, 1 every field, n every n-th
    protocol_version: int = 1


class SessionChunk(msgspec.Struct, frozen=True, kw_only=True):
    """The attachment of a `recorder/fetch` reply, whose payload is the piece's bytes: which
    file of which session (`mcap` or `summary`), where the piece starts, and the whole
    file's size and SHA-256 (hex), which the copy is checked against."""

    name: str
    file: str
    offset: int
    total_bytes: int
    sha256: str


ErrorKind = Literal["refused", "busy", "internal"]


class ErrorReply(msgspec.Struct, frozen=True, kw_only=True):
    """Payload of a `reply_err`: what was wrong, with which parameter ("" when the query's
    parameters are not at fault, e.g. the service is busy), and what is allowed (or what to
    do). Values given in the query are echoed only shortened."""

    error: str
    parameter: str = ""
    allowed: str = ""
    # "refused": the query cannot be carried out as asked; "busy": not now (the service is
    # doing something else: asking again later may succeed); "internal": the service failed.
    kind: ErrorKind = "refused"


# The message type carried on each published key of protocol.keys.KEY_TABLE.
STREAM_TYPES: Final[dict[str, type[Message]]] = {
    "world_truth": TruthSample,
    "world_encoder": EncoderSample,
    "world_field": CameraField,
    "world_events": WorldEvent,
    "world_status": WorldStatus,
    "head_status": HeadStatus,
    "vision_status": VisionStatus,
    "world_cmd_pan": PanCommand,
    "world_cmd_zoom": ZoomCommand,
    "world_cmd_arc": ArcSetpoint,
    "head_events": HeadEvent,
    "target_status": MotionStatus,
    "head_record": HeadRecord,
    "vision_error": VisionError,
    "target_pose": TargetPose,
    "zoom_status": ZoomControlStatus,
}

# Published keys that carry a struct that is not a Message (no stamp or seq of a sender).
STATUS_TYPES: Final[dict[str, type[msgspec.Struct]]] = {
    "recorder_status": SessionInfo,
}

# The reply type of each queryable (recorder/sessions arrives with the recorder).
REPLY_TYPES: Final[dict[str, type[msgspec.Struct]]] = {
    "target_motion": MotionPlan,
    "analysis_bounds": BoundsReply,
    "analysis_zoom": ZoomReply,
    "analysis_model": ModelReply,
    "zoom_auto": ZoomControlStatus,
}
