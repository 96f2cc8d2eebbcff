"""What `fixlab view` computes, apart from how it shows it (services/view.py): which samples it
shows (it shows fewer than the lab sends, so that it never holds the loop back), the field
shrunk for display with the matcher's window, the found target and the +-FOV/2 frame on it,
the target reconstructed from the head's record, the head loop's timing, the delay from
a field's exposure, and what the view's own page is sent (PageFeed: each event whole). Pure:
times are passed in, nothing is sent or drawn here.
"""

from __future__ import annotations

import base64
import math
import re
from collections import deque
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

from analysis.optics import fov_deg
from protocol.messages import CameraField, HeadRecord, Optics, VisionError

FloatArray = npt.NDArray[np.float64]
PLOT_WINDOW_S = 20.0  # the span of time the viewers' plots show
HEAD_RATE_HZ = 565  # the head loop's rate, as the screen says what it leaves out


@dataclass(frozen=True, slots=True, kw_only=True)
class ViewRates:
    """How much of the lab the view shows: `field_hz` times a second it sends the viewer one
    batch (the newest camera field, shrunk by `field_scale` in both directions, and the 565 Hz
    head record thinned to `plot_hz` since the last batch). The batches are few on purpose:
    Rerun's viewer takes in incoming messages for about 10 ms per frame it draws, and a
    software-rendered browser on a loaded CPU draws a frame every few seconds, so each message
    a second more is a queue that grows (measured: 65 messages a second kept the browser
    minutes behind; see the README's `fixlab view`)."""

    field_hz: float = 1.0
    field_scale: int = 2
    plot_hz: float = 25.0
    window_s: float = 3.0  # head record kept to reconstruct the target (>> T_V)

    def __post_init__(self) -> None:
        if not (self.field_hz > 0 and self.plot_hz > 0 and self.field_scale >= 1
                and self.window_s > 0):
            raise ValueError("view rates must be positive (field_scale >= 1)")

    @property
    def send_period_s(self) -> float:
        """How often the view sends the viewer a batch: once per field shown."""
        return 1.0 / self.field_hz

    def describe(self, field_rate_hz: float, width_px: int, height_px: int) -> str:
        """What the screen says about what it leaves out."""
        return (f"fields shown: at most {self.field_hz:g} of {field_rate_hz:g} a second, at "
                f"{width_px // self.field_scale}x{height_px // self.field_scale} of "
                f"{width_px}x{height_px}; head record plotted at {self.plot_hz:g} Hz of "
                f"{HEAD_RATE_HZ}; "
                f"sent to the viewer {self.field_hz:g} times a second, the plots in between "
                "arrive with the next field (a slow, software-rendered viewer falls behind "
                "with more)")

    def brief(self, field_rate_hz: float, width_px: int, height_px: int) -> str:
        """The same in a line: "1 field/s of 59.94, 320x240 of 640x480; ..."."""
        return (f"{self.field_hz:g} field/s of {field_rate_hz:g}, {width_px // self.field_scale}"
                f"x{height_px // self.field_scale} of {width_px}x{height_px}; head record "
                f"{self.plot_hz:g} Hz of {HEAD_RATE_HZ}")


class Throttle:
    """Lets a sample through when at least 1/rate_hz has passed since the last one let
    through (by the sample's own time, so a burst is thinned, not queued)."""

    def __init__(self, rate_hz: float) -> None:
        self.period_s = 1.0 / rate_hz
        self._last_s: float | None = None

    def due(self, t_s: float) -> bool:
        if self._last_s is not None and 0.0 <= t_s - self._last_s < self.period_s:
            return False
        self._last_s = t_s
        return True


def shrink(pixels: bytes, width_px: int, height_px: int, scale: int) -> npt.NDArray[np.uint8]:
    """A mono8 field as an image `scale` times smaller each way (every scale-th pixel: the
    cheapest, and it keeps the noise the matcher sees). ValueError if the bytes do not fit."""
    if len(pixels) != width_px * height_px:
        raise ValueError(f"a {width_px}x{height_px} field has {width_px * height_px} bytes, "
                         f"not {len(pixels)}")
    image = np.frombuffer(pixels, dtype=np.uint8).reshape(height_px, width_px)
    return np.ascontiguousarray(image[::scale, ::scale])


@dataclass(frozen=True, slots=True)
class Box:
    """A rectangle in the shown image's pixels: centre and half sizes."""

    cx: float
    cy: float
    half_w: float
    half_h: float

    def corners(self) -> list[tuple[float, float]]:
        """The closed outline, for a line strip."""
        x0, x1 = self.cx - self.half_w, self.cx + self.half_w
        y0, y1 = self.cy - self.half_h, self.cy + self.half_h
        return [(x0, y0), (x1, y0), (x1, y1), (x0, y1), (x0, y0)]


@dataclass(frozen=True, slots=True)
class FieldOverlay:
    """What is drawn on a shown field: the matcher's search window (around where it last
    found the target), the target it found, and the +-FOV/2 frame (the field's edges,
    labelled with the angle: a visual error beyond it loses the target)."""

    fov_half_deg: float
    frame: Box
    window: Box | None
    target: Box | None
    score: float | None


def field_overlay(meta: CameraField, found: VisionError | None, last_u_px: float | None,
                  optics: Optics, *, search_margin_deg: float, template_px: float,
                  scale: int) -> FieldOverlay:
    """The overlay of one field, in the shown (shrunk) image's pixels. `found` is the match in
    this field, `last_u_px` the column of the match before it (where the window was). The
    pan is the only axis: the target's row is the field's middle."""
    f_px = meta.focal_mm / (optics.sensor_width_mm / meta.width_px)
    cy = (meta.height_px - 1) / 2.0 / scale
    half = template_px / 2.0 / scale
    margin = math.radians(search_margin_deg) * f_px / scale
    frame = Box((meta.width_px - 1) / 2.0 / scale, cy, meta.width_px / 2.0 / scale,
                meta.height_px / 2.0 / scale)
    window = (Box(last_u_px / scale, cy, half + margin, half + margin)
              if last_u_px is not None else None)
    target = (Box(found.u_px / scale, cy, half, half)
              if found is not None and not found.lost else None)
    return FieldOverlay(fov_half_deg=fov_deg(meta.focal_mm, optics.sensor_width_mm) / 2.0,
                        frame=frame, window=window, target=target,
                        score=found.score if found is not None else None)


def template_px(optics: Optics, focal_mm: float, plate_m: float, distance_m: float) -> float:
    """The target's size in the field, in pixels (as the matcher sizes its template)."""
    return plate_m / distance_m * focal_mm / (optics.sensor_width_mm / optics.width_px)


def exposure_end_epoch_s(hlc_epoch_s: float, meta: CameraField) -> float:
    """When a field's exposure ended, on the epoch: the router's HLC time of the field less
    the world's readout (from the end of the exposure to its publication)."""
    return hlc_epoch_s - meta.readout_s


class HeadHistory:
    """The head's record as the view keeps it: the last `window_s` of (stamp, pan, error) on
    the head's clock, to reconstruct the target as the paper does."""

    def __init__(self, window_s: float) -> None:
        self.window_s = window_s
        self._rows: deque[tuple[float, float, float]] = deque()
        self._reconstructed_to_s = -math.inf

    def add(self, record: HeadRecord) -> None:
        self._rows.append((record.stamp_s, record.pan_deg, record.visual_error_deg))
        while self._rows and self._rows[0][0] < record.stamp_s - self.window_s:
            self._rows.popleft()

    def new_target(self, T_V_s: float, K_V: float) -> tuple[FloatArray, FloatArray]:
        """The reconstructed target, pan(t) + error(t + T_V) / K_V, at the stamps not yet
        returned (those at least T_V old: their later error has arrived)."""
        # Imported here: the CLI reads ViewRates' defaults to build its parser, and
        # analysis.identify brings scipy.signal (seconds to import on a loaded machine).
        from analysis.identify import reconstruct_target

        if len(self._rows) < 2:
            return np.empty(0), np.empty(0)
        t, pan, error = (np.array(c) for c in zip(*self._rows, strict=True))
        t_rec, target = reconstruct_target(t, pan, error, T_V_s, K_V)
        fresh = t_rec > self._reconstructed_to_s
        if np.any(fresh):
            self._reconstructed_to_s = float(t_rec[fresh][-1])
        return t_rec[fresh], target[fresh]

    def period_ms(self, last_s: float = 1.0) -> tuple[float, float] | None:
        """The head loop's period over its last `last_s` of records (its own stamps): median
        and p99, in ms; None with fewer than 10 records."""
        t = np.array([row[0] for row in self._rows])
        t = t[t >= t[-1] - last_s] if len(t) else t
        if len(t) < 10:
            return None
        periods_ms = np.diff(t) * 1e3
        return float(np.median(periods_ms)), float(np.percentile(periods_ms, 99))


@dataclass(frozen=True, slots=True)
class Frame:
    """One display tick: what the sinks show (services/view.py makes it)."""

    now_epoch_s: float
    field_image: npt.NDArray[np.uint8] | None
    field_epoch_s: float | None
    exposure_end_epoch_s: float | None
    overlay: FieldOverlay | None
    records: list[tuple[float, HeadRecord]]  # thinned to plot_hz (epoch s, record)
    target: list[tuple[float, float]]  # reconstructed (epoch s, deg), thinned
    status_markdown: str
    focal_mm: float | None
    rates_line: str = ""  # ViewRates.brief of the field shown


# Labels of status lines the page shows in its own way (its footer, its legend, its header).
STATUS_SHOWN, STATUS_OVERLAY, STATUS_DELAY = "view", "on the field", "delay"
_LABELLED = re.compile(r"^\*\*(.+?)\*\*\s*(.*)$", re.DOTALL)


def status_parts(markdown: str) -> list[tuple[str, str]]:
    """The status text as (label, text) lines: "**head loop** period ..." is ("head loop",
    "period ..."); a line without a bold label has the label ""."""
    parts = []
    for line in markdown.split("\n\n"):
        if not line.strip():
            continue
        labelled = _LABELLED.match(line.strip())
        parts.append((labelled[1], labelled[2]) if labelled else ("", line.strip()))
    return parts


def _ms(t_s: float) -> float:
    return round(t_s, 3)


def _value(v: float | None) -> float | None:
    return None if v is None or not math.isfinite(v) else round(v, 4)


class PageFeed:
    """What the view's own page is sent, one event per Frame. Each event is whole: the newest
    field and the last `window_s` of every plot, so that a browser that connects late, or that
    is slow and gets only the newest event (the older one dropped), loses nothing but time.
    The ±FOV/2 of a head record is the one of the field shown before it (as Rerun's plot)."""

    def __init__(self, window_s: float = PLOT_WINDOW_S) -> None:
        self.window_s = window_s
        self._head: deque[tuple[float, float, float, float | None]] = deque()
        self._target: deque[tuple[float, float]] = deque()
        self._focal: deque[tuple[float, float]] = deque()
        self._fov_half_deg: float | None = None
        self._field: dict[str, Any] | None = None
        self._rates = ""
        self._seq = 0

    def event(self, frame: Frame, image: bytes | None) -> dict[str, Any]:
        """The event for `frame`; `image` is its field encoded (JPEG or PNG), None when the
        frame has no new field (the page keeps showing the last one, and says how old)."""
        self._seq += 1
        new_field = False
        if frame.overlay is not None:
            self._fov_half_deg = frame.overlay.fov_half_deg
        if image is not None and frame.exposure_end_epoch_s is not None:
            new_field = True
            kind = "png" if image[:4] == b"\x89PNG" else "jpeg"
            self._field = {
                "image": f"data:image/{kind};base64," + base64.b64encode(image).decode(),
                "exposure_end_epoch_s": frame.exposure_end_epoch_s,
                "field_epoch_s": frame.field_epoch_s,
                "focal_mm": frame.focal_mm,
                "fov_half_deg": self._fov_half_deg,
                "sent_delay_ms": round((frame.now_epoch_s - frame.exposure_end_epoch_s) * 1e3),
            }
            if frame.focal_mm is not None:
                self._focal.append((frame.exposure_end_epoch_s, frame.focal_mm))
        if frame.rates_line:
            self._rates = frame.rates_line
        for t, record in frame.records:
            self._head.append((t, record.pan_deg, record.visual_error_deg, self._fov_half_deg))
        self._target.extend(frame.target)
        oldest = frame.now_epoch_s - self.window_s
        for rows in (self._head, self._target, self._focal):
            while rows and rows[0][0] < oldest:
                rows.popleft()
        return {
            "seq": self._seq,
            "now_epoch_s": frame.now_epoch_s,
            "window_s": self.window_s,
            "new_field": new_field,
            "field": self._field,
            "rates": self._rates,
            "status": [list(part) for part in status_parts(frame.status_markdown)
                       if part[0] not in (STATUS_SHOWN, STATUS_OVERLAY, STATUS_DELAY)],
            "plots": {
                "head": {"t": [_ms(r[0]) for r in self._head],
                         "pan_deg": [_value(r[1]) for r in self._head],
                         "visual_error_deg": [_value(r[2]) for r in self._head],
                         "fov_half_deg": [_value(r[3]) for r in self._head]},
                "target": {"t": [_ms(t) for t, _ in self._target],
                           "target_deg": [_value(v) for _, v in self._target]},
                "focal": {"t": [_ms(t) for t, _ in self._focal],
                          "focal_mm": [_value(v) for _, v in self._focal]},
            },
        }
