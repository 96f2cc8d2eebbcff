"""The configuration schema shared by every service, read from a TOML file.

A file holds the common settings at the top level and a table per concern, for example:

    connect = ["tcp/127.0.0.1:7447"]
    prefix = "fixlab"
    clock_offset_s = 0.25
    clock_drift_ppm = 40.0

    [model]
    K_C = 0.2

    [optics]
    sensor_width_mm = 6.4

Command-line flags override the file. Unknown keys are an error, so a typo never passes
silently.
"""

from __future__ import annotations

import math
import tomllib
from pathlib import Path

import msgspec

from protocol.keys import DEFAULT_PREFIX, DEFAULT_ROUTER_ENDPOINT, Keys
from protocol.messages import (
    PAN_MAX_ACCELERATION_DPS2,
    PAN_MAX_VELOCITY_DPS,
    FixationModel,
    Optics,
)
from protocol.paper import PAPER

PHYSICS_RATE_HZ = PAPER.encoder_rate_hz  # the world's tick: the pan motor, encoder, exposures
# At most this many world ticks per PhysX step (14 ms at 565 Hz): the arm stays within
# ~0.11 deg of the 565 Hz arm on the fastest ramp there; at 20 (35 ms), 1.5 deg off.
MAX_ARM_PHYSICS_TICKS = 8
HEAD_LAWS = ("p", "predictive")  # the head controller's control laws (head.law)


class WorldConfig(msgspec.Struct, frozen=True, kw_only=True, forbid_unknown_fields=True):
    """The simulated world (`[world]`). The motor constants are the plant's own; the
    analysis's `[model]` is what the analysis believes about it."""

    renderer: str = "auto"  # "auto" (SAPIEN's where a Vulkan device exists), "projection", "sapien"
    focal_mm: float = PAPER.focal_mm
    field_rate_hz: float = PAPER.field_rate_hz
    exposure_s: float = 0.0167  # light integration per field, clamped to the field period
    noise_dn: float = 2.0  # sensor noise, standard deviation in grey levels
    seed: int = 0
    # The plant's own motor constants, calibrated so that the paper's method (a fit of its
    # continuous G(s), T_V = 50 ms, to a Table 1 campaign) gives its T_A = 0.025 s and
    # K_A = 55: with the paper's values here that fit gives 0.026 s and 55.4, because G(s)
    # takes the controller's hold, the transports and the loops' scheduling for motor lag
    # (README, "How the world's motor constants were chosen"). The sampled-data fit
    # recovers these values themselves.
    T_A_s: float = 0.0223  # pan motor lag
    K_A: float = 54.1  # pan motor gain, 1/s
    pan_limit_deg: float = 90.0  # mechanical stops of the pan axis
    max_pan_speed_dps: float = 300.0  # a pan command asking for more is refused
    # The motor's own limits: a command within max_pan_speed_dps is taken, and the motor
    # clips (sim/motor.py), said on world/events.
    pan_max_velocity_dps: float = PAN_MAX_VELOCITY_DPS
    pan_max_acceleration_dps2: float = PAN_MAX_ACCELERATION_DPS2
    # The motorized zoom's time across the lens's whole range (12.5-125 mm), at a constant
    # rate of log focal length: 1 s, as a broadcast-style motorized zoom (not a data sheet).
    zoom_range_s: float = 1.0
    dead_man_s: float = 0.2  # no pan command for this long: the motor is commanded to stop
    radius_m: float = PAPER.sinusoid_radius_m  # where the target starts on its arc
    # The target arm's joint limits (sim/puma560.py) times this: arc setpoints beyond them
    # are refused. 1 is the Puma's; more only for an idealized arm (a validation sweep's).
    arm_limit_scale: float = 1.0
    nodal_offset_m: float = -0.1489  # lens nodal point along the optical axis from the pan axis
    # World ticks (1/565 s: the motor, the exposures' sub-samples, the encoder) per PhysX
    # step of the target arm, the only body PhysX moves; the plate's pose in between is
    # interpolated (sim/scene.py). 4 (141 Hz, 7.1 ms steps): a quarter of PhysX's cost
    # (~31 ms of CPU per lab-second saved), its drives' 50 ms time constant still 7 steps,
    # the plate within 0.55 mm and 0.024 deg of arc of the 565 Hz arm on the paper's fastest
    # sinusoid, 1.2 mm and 0.05 deg on its fastest ramp (tests/sim/test_arm_physics.py), and
    # the Table 1 fits and Table 2 slopes within 0.03 % of it. 1: PhysX at every tick.
    arm_physics_ticks: int = 4

    def __post_init__(self) -> None:
        if self.renderer not in ("auto", "projection", "sapien"):
            raise ValueError(f"world.renderer {self.renderer!r}: auto, projection or sapien")
        positive = ("field_rate_hz", "exposure_s", "T_A_s", "K_A", "pan_limit_deg",
                    "max_pan_speed_dps", "pan_max_velocity_dps", "pan_max_acceleration_dps2",
                    "dead_man_s", "radius_m", "arm_limit_scale", "zoom_range_s")
        for name in positive:
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"world.{name} must be a positive number, not {value!r}")
        if not (math.isfinite(self.noise_dn) and self.noise_dn >= 0):
            raise ValueError("world.noise_dn must be >= 0")
        if not 1 <= self.arm_physics_ticks <= MAX_ARM_PHYSICS_TICKS:
            raise ValueError(f"world.arm_physics_ticks must be 1 to {MAX_ARM_PHYSICS_TICKS} "
                             f"(world ticks per PhysX step), not {self.arm_physics_ticks!r}")


class VisionConfig(msgspec.Struct, frozen=True, kw_only=True, forbid_unknown_fields=True):
    """The vision server (`[vision]`)."""

    latency_s: float = PAPER.T_V_s  # counted from the start of a field's exposure
    score_threshold: float = 0.5  # NCC peak below this: the target is lost
    search_margin_deg: float = 2.0  # the search window around the last position, each side
    # How far the target is from the lens's nodal point, which sets the template's size: the
    # sinusoid runs' 1.34 m radius plus the nodal point's 0.149 m behind the pan axis.
    target_distance_m: float = 1.489
    queue_fields: int = 1  # fields waiting for the matcher; beyond this the oldest is skipped

    def __post_init__(self) -> None:
        for name in ("latency_s", "search_margin_deg", "target_distance_m"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"vision.{name} must be a positive number, not {value!r}")
        if not 0 < self.score_threshold < 1:
            raise ValueError("vision.score_threshold must be in (0, 1)")
        if self.queue_fields < 1:
            raise ValueError("vision.queue_fields must be at least 1")


class HeadConfig(msgspec.Struct, frozen=True, kw_only=True, forbid_unknown_fields=True):
    """The head controller (`[head]`)."""

    law: str = "p"  # "p": the paper's u = K_C e; "predictive": services/head/laws.py
    K_C: float = PAPER.K_C  # the proportional gain
    rate_hz: float = PAPER.encoder_rate_hz
    # No fresh visual error for this long: stop commanding. Three fields (50 ms): the loop's
    # model takes a new error each field, and the head adds K_C x the error it holds every
    # cycle, so an error kept longer acts as a larger gain. With 200 ms, a vision stalled on
    # a loaded machine let a -1.4 deg error drive the pan from -1.7 to -8.4 deg, the
    # errors after it to +18.4 deg, and the target was lost for good (soak, 2026-12-18).
    hold_after_s: float = 0.05
    # Holding this long with the target lost: turn the pan back home (0 deg, where the target
    # robot parks between motions), where vision finds the target again (0: never). Without
    # it a lab that lost the target stayed lost, and every later run was refused.
    home_after_s: float = 2.0
    # The predictive law (services/head/laws.py; its loop in analysis/predictive.py).
    # An alpha-beta estimator on the reconstructed target, once per field. What limits the
    # prediction is the estimator's lag, not noise (the NCC's sub-pixel noise is ~0.001 deg,
    # so even beta / T = 72/s makes only ~0.07 deg/s of velocity noise): beta is well above
    # the steady Kalman gain of a constant-velocity target (0.17 for alpha 0.5, Kalata's
    # relation), so the velocity follows a 1 Hz target with a few degrees of lag.
    # analysis/predictive.py: with K_P below, the error at 1 Hz is 0.29 of the amplitude
    # (the P law's 0.70), the ramp's steady error ~0, at the price of a 5.2 dB gain peak at
    # 3.5 Hz, above 3.2 Hz where neither law tracks (analysis/predictive.py margins).
    alpha: float = 0.5
    beta: float = 1.2
    # How hard the encoder's own loop (rate = v + K_P (target - pan)) pulls the pan to the
    # predicted target, 1/s: damped at 1 / (2 sqrt(K_P T_A)) = 0.65 with the motor's
    # T_A = 25 ms; more follows faster and raises the peak (20/s: 7.5 dB).
    K_P_per_s: float = 12.0
    # The age of a visual error when it arrives, to the middle of its exposure: the
    # vision's T_V less half a field (the error is the exposure's mean).
    predict_delay_s: float = PAPER.T_V_s - 0.5 / PAPER.field_rate_hz
    lead_s: float = 0.0  # predict this far past now (0: the pan aims at the target now)

    def __post_init__(self) -> None:
        if self.law not in HEAD_LAWS:
            raise ValueError(f"head.law {self.law!r}: one of {', '.join(HEAD_LAWS)}")
        for name in ("K_C", "rate_hz", "hold_after_s", "alpha", "beta", "K_P_per_s",
                     "predict_delay_s"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"head.{name} must be a positive number, not {value!r}")
        if not 2 * self.alpha + self.beta < 4:
            raise ValueError("head: the alpha-beta estimator is stable only for "
                             "2 alpha + beta < 4")
        for name in ("lead_s", "home_after_s"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0):
                raise ValueError(f"head.{name} must be >= 0, not {value!r}")


class RecorderConfig(msgspec.Struct, frozen=True, kw_only=True, forbid_unknown_fields=True):
    """The recorder (`[recorder]`)."""

    # A session that receives nothing under the prefix for this long (the router or the lab
    # went away) is closed as failed "no data for N s", so that it never blocks the next run.
    idle_close_s: float = 10.0

    def __post_init__(self) -> None:
        if not (math.isfinite(self.idle_close_s) and self.idle_close_s > 0):
            raise ValueError("recorder.idle_close_s must be a positive number of seconds")


class AnalysisConfig(msgspec.Struct, frozen=True, kw_only=True, forbid_unknown_fields=True):
    """The analysis service (`[analysis]`)."""

    # `analysis/load` reads model files only under $FIXLAB_HOME and this folder ("": none).
    models_dir: str = ""
    max_model_bytes: int = 1_000_000

    def __post_init__(self) -> None:
        if self.max_model_bytes <= 0:
            raise ValueError("analysis.max_model_bytes must be positive")


class ServiceConfig(msgspec.Struct, frozen=True, kw_only=True, forbid_unknown_fields=True):
    """What every service is configured with."""

    connect: tuple[str, ...] = (DEFAULT_ROUTER_ENDPOINT,)
    listen: tuple[str, ...] = ()
    # A router's links to other routers (a lab across hosts: the router's --connect); the
    # services' `connect` above is where they find their router, never a router's own.
    router_connect: tuple[str, ...] = ()
    # A folder of `fixlab certs`: every link is mutual TLS with this service's certificate,
    # and a router enforces the lab's access rules (services/security.py). Empty: plain links.
    tls_dir: str = ""
    prefix: str = DEFAULT_PREFIX
    clock_offset_s: float = 0.0
    clock_drift_ppm: float = 0.0
    # SCHED_FIFO priority of the loops that are the plant (the world's physics, the head's
    # control loop) where the process may have it (root, CAP_SYS_NICE, an rtprio limit);
    # 0: the plain policy. Without it, on a loaded 2-core machine the world's steps slip.
    # The world's render thread (the camera's readout) runs RENDER_PRIORITY_BELOW under it.
    realtime_priority: int = 50
    # Those processes' pages locked in RAM (mlockall, current and future, as ros2_control
    # does) where permitted: no loop waits for a page fault or swap. It costs RAM: every
    # thread's whole stack and malloc arena is resident (world ~0.95 GB, head ~0.85 GB).
    lock_memory: bool = True
    model: FixationModel = msgspec.field(default_factory=FixationModel)
    optics: Optics = msgspec.field(default_factory=Optics)
    world: WorldConfig = msgspec.field(default_factory=WorldConfig)
    vision: VisionConfig = msgspec.field(default_factory=VisionConfig)
    head: HeadConfig = msgspec.field(default_factory=HeadConfig)
    recorder: RecorderConfig = msgspec.field(default_factory=RecorderConfig)
    analysis: AnalysisConfig = msgspec.field(default_factory=AnalysisConfig)

    def __post_init__(self) -> None:
        Keys(self.prefix)  # raises on a bad prefix
        for name in ("clock_offset_s", "clock_drift_ppm"):
            if not math.isfinite(getattr(self, name)):
                raise ValueError(f"{name} must be a finite number")
        if not 0 <= self.realtime_priority <= 99:
            raise ValueError("realtime_priority must be 0 (off) to 99")
        o = self.optics
        if not 0 < o.focal_min_mm < o.focal_max_mm:
            raise ValueError("optics: need 0 < focal_min_mm < focal_max_mm")
        if min(o.sensor_width_mm, o.sensor_height_mm) <= 0 or min(o.width_px, o.height_px) <= 0:
            raise ValueError("optics: sensor size and pixel grid must be positive")


class ConfigError(ValueError):
    """A configuration file that cannot be read or does not match the schema."""


def load_config(path: Path | None) -> ServiceConfig:
    """Read a TOML configuration file (None: all defaults)."""
    if path is None:
        return ServiceConfig()
    try:
        raw = tomllib.loads(path.read_text(encoding="utf-8"))
        return msgspec.convert(raw, ServiceConfig)
    except OSError as exc:
        raise ConfigError(f"cannot read config {path}: {exc.strerror}") from exc
    except (tomllib.TOMLDecodeError, msgspec.ValidationError, ValueError) as exc:
        raise ConfigError(f"config {path}: {exc}") from exc
