"""The vision server's pure core: find the target in a field by normalized
cross-correlation, coarse to fine, and turn its position into a visual error in degrees.

OpenCV does the matching (`matchTemplate` with TM_CCOEFF_NORMED, `pyrDown`); what is ours is
the strategy: search a window around the last position (the whole field when lost) at a
pyramid level where the template is about 16-32 pixels, refine level by level down to full
resolution a few pixels around the peak found above (so the cost does not grow with the focal
length), and fit a parabola through the peak and its neighbours for the sub-pixel position.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import cv2
import msgspec
import numpy as np
import numpy.typing as npt

from protocol.codec import DecodeError, decode
from protocol.keys import Keys
from protocol.messages import CameraField, ClockSetting, Optics, VisionError, VisionStatus
from services.bus import Bus, Received, Sequences
from services.reporting import shorten
from services.timing import DurationCounter
from sim.camera import Intrinsics, intrinsics

Mono8 = npt.NDArray[np.uint8]
CvImage = npt.NDArray[Any]  # what OpenCV's stubs return
COARSE_TEMPLATE_PX = 16  # the coarse search's template is at least this big
REFINE_RADIUS_PX = 2  # pixels searched each way around the peak of the level above
FINE_TEMPLATE_PX = 96  # the refinement stops at the level where the template is this big
TEMPLATE_CACHE = 16  # templates kept (one per focal length): a zoom sweep, not a flood
MAX_FIELD_TIME_S = 1e12  # a field's times beyond this (seconds on a clock) are absurd


class BadField(ValueError):
    """A camera field vision cannot use (malformed, wrong size, beyond the lens)."""


def read_field(pixels: bytes, attachment: bytes | None, optics: Optics
               ) -> tuple[CameraField, Mono8]:
    """A field's metadata and image, checked against the camera (its pixel grid, its lens
    and sane times); BadField says what is wrong."""
    if attachment is None:
        raise BadField("a camera field without its CameraField attachment")
    try:
        meta = decode(attachment, CameraField)
    except DecodeError as exc:
        raise BadField(f"malformed CameraField attachment: {shorten(str(exc))}") from None
    if (meta.width_px, meta.height_px) != (optics.width_px, optics.height_px):
        raise BadField(f"a {shorten(meta.width_px)}x{shorten(meta.height_px)} field; the "
                       f"camera's is {optics.width_px}x{optics.height_px}")
    if len(pixels) != meta.width_px * meta.height_px:
        raise BadField(f"{len(pixels)} bytes for a {meta.width_px}x{meta.height_px} mono8 field")
    lens = optics.lens_problem(meta.focal_mm)
    if lens is not None:
        raise BadField(lens)
    times = (meta.stamp_s, meta.exposure_start_s, meta.exposure_end_s, meta.readout_s)
    if not all(math.isfinite(t) and abs(t) <= MAX_FIELD_TIME_S for t in times) or not (
            0 <= meta.exposure_end_s - meta.exposure_start_s <= 1.0 and meta.readout_s >= 0):
        raise BadField("the field's times are absurd (exposure_start_s, exposure_end_s, "
                       "readout_s: finite, an exposure of at most 1 s, a readout >= 0)")
    image = np.frombuffer(pixels, np.uint8).reshape(meta.height_px, meta.width_px)
    return meta, image


@dataclass(frozen=True, slots=True)
class Detection:
    u_px: float  # the target's centre, column
    v_px: float  # and row
    score: float  # NCC peak at full resolution
    lost: bool
    visual_error_deg: float  # positive: the target is left of centre


def _subpixel(scores: CvImage, x: int, y: int) -> tuple[float, float]:
    """Parabola through the peak and its two neighbours, along each axis."""

    def offset(minus: float, centre: float, plus: float) -> float:
        denominator = float(minus) - 2.0 * float(centre) + float(plus)
        return 0.0 if denominator >= 0 else 0.5 * (float(minus) - float(plus)) / denominator

    h, w = scores.shape
    dx = offset(scores[y, x - 1], scores[y, x], scores[y, x + 1]) if 0 < x < w - 1 else 0.0
    dy = offset(scores[y - 1, x], scores[y, x], scores[y + 1, x]) if 0 < y < h - 1 else 0.0
    return x + dx, y + dy



def _median_level(levels: Mono8) -> int:
    """int(np.median(levels)), by a partial sort about the middle (np.median's machinery
    cost twice a sort, a sort twice this)."""
    n = len(levels)
    middle = [n // 2] if n % 2 else [n // 2 - 1, n // 2]
    ordered = np.partition(levels, middle)
    if n % 2:
        return int(ordered[n // 2])
    return int((float(ordered[n // 2 - 1]) + float(ordered[n // 2])) / 2)


class PaddedField:
    """A field extended by `pad` pixels on every side with the background's level (its top
    and bottom rows' median), as cv2.copyMakeBorder would make it, without the copy: a part
    of it is a view of the field where it lies inside, and is padded on its own where not
    (the background's median then taken once)."""

    def __init__(self, image: Mono8, pad: int) -> None:
        self.image, self.pad = image, pad
        self.shape = (image.shape[0] + 2 * pad, image.shape[1] + 2 * pad)
        self._background: int | None = None

    def background(self) -> int:
        if self._background is None:
            self._background = _median_level(np.concatenate([self.image[0], self.image[-1]]))
        return self._background

    def region(self, y0: int, y1: int, x0: int, x1: int) -> CvImage:
        """padded[y0:y1, x0:x1] (0 <= y0 <= y1 <= its height, and so for x)."""
        pad, (height, width) = self.pad, self.image.shape
        # The field's rows and columns in it, and the padding's on each side.
        iy0, iy1 = min(max(y0 - pad, 0), height), min(max(y1 - pad, 0), height)
        ix0, ix1 = min(max(x0 - pad, 0), width), min(max(x1 - pad, 0), width)
        if iy1 <= iy0 or ix1 <= ix0:  # (all of it padding)
            return np.full((y1 - y0, x1 - x0), self.background(), np.uint8)
        top, left = iy0 + pad - y0, ix0 + pad - x0
        bottom, right = y1 - y0 - top - (iy1 - iy0), x1 - x0 - left - (ix1 - ix0)
        inside = self.image[iy0:iy1, ix0:ix1]
        if not (top or bottom or left or right):
            return inside
        return cv2.copyMakeBorder(inside, top, bottom, left, right, cv2.BORDER_CONSTANT,
                                  value=self.background())


class TargetTracker:
    """Finds one known planar target, field after field."""

    def __init__(self, texture: Mono8, plate_size_m: float, optics: Optics, *,
                 target_distance_m: float, score_threshold: float, search_margin_deg: float
                 ) -> None:
        self.texture = texture
        self.plate_size_m = plate_size_m
        self.optics = optics
        self.target_distance_m = target_distance_m
        self.score_threshold = score_threshold
        self.search_margin_deg = search_margin_deg
        self._templates: dict[float, tuple[Intrinsics, CvImage, list[CvImage], int]] = {}
        self.last: tuple[float, float] | None = None  # where the target was last found

    def _template(self, focal_mm: float
                  ) -> tuple[Intrinsics, CvImage, list[CvImage], int]:
        """The camera at this focal length, the template as the target appears at it, and
        the template's pyramid."""
        if focal_mm not in self._templates:
            if len(self._templates) >= TEMPLATE_CACHE:
                del self._templates[next(iter(self._templates))]  # the oldest
            k = intrinsics(self.optics, focal_mm)
            size = max(8, round(self.plate_size_m / self.target_distance_m * k.fx_px))
            # Down the texture's own Gaussian pyramid first, as the renderers' mipmaps are
            # built (sim/render.py), then the last step by area: the template is then filtered
            # as the field's image of the plate is.
            source: CvImage = self.texture
            while min(source.shape) >= 2 * size:
                source = cv2.pyrDown(source)
            full = cv2.resize(source, (size, size), interpolation=cv2.INTER_AREA)
            levels = max(0, int(math.log2(size / COARSE_TEMPLATE_PX)))
            pyramid = [full]
            for _ in range(levels):
                pyramid.append(cv2.pyrDown(pyramid[-1]))
            self._templates[focal_mm] = (k, full, pyramid, levels)
        return self._templates[focal_mm]

    def find(self, image: Mono8, focal_mm: float) -> Detection:
        k, template, pyramid, levels = self._template(focal_mm)
        size = template.shape[0]
        # A target partly out of the field is still found: the field is extended by half a
        # template on every side with the background's level (its border's median), so the
        # template fits as long as the target's centre is in the field.
        pad = size // 2
        detection = self._find(self._padded(image, pad), k, template, pyramid, levels)
        if detection.lost:
            return detection
        u, v = detection.u_px - pad, detection.v_px - pad
        if not (0.0 <= u < k.width_px and 0.0 <= v < k.height_px):
            return self._lost(k, detection.score)
        self.last = (u, v)
        return Detection(u_px=u, v_px=v, score=detection.score, lost=False,
                         visual_error_deg=k.horizontal_angle_deg(u))

    def _padded(self, image: Mono8, pad: int) -> PaddedField:
        """The field extended by `pad` on every side, as the search reads it."""
        return PaddedField(image, pad)

    def _find(self, image: PaddedField, k: Intrinsics, template: CvImage,
              pyramid: list[CvImage], levels: int) -> Detection:
        """The match in a padded field (coordinates in it, not yet the camera's)."""
        size = template.shape[0]
        height, width = image.shape
        pad = size // 2
        # The region to search, in full-resolution pixels (top-left corners of the template).
        if self.last is None:
            x0, y0, x1, y1 = 0, 0, width - size, height - size
        else:
            margin = round(math.radians(self.search_margin_deg) * k.fx_px)
            cu, cv = self.last[0] + pad, self.last[1] + pad
            x0 = max(0, round(cu - (size - 1) / 2) - margin)
            y0 = max(0, round(cv - (size - 1) / 2) - margin)
            x1 = min(width - size, round(cu - (size - 1) / 2) + margin)
            y1 = min(height - size, round(cv - (size - 1) / 2) + margin)
        if x1 < x0 or y1 < y0:  # the template no longer fits in the field
            return self._lost(k)
        step = 2**levels
        # Coarse: the search region (plus the template) at the coarse level.
        rx0, ry0 = (x0 // step) * step, (y0 // step) * step
        region = image.region(ry0, min(height, y1 + size + step), rx0,
                              min(width, x1 + size + step))
        levels_of_region: list[CvImage] = [region]
        for _ in range(levels):
            levels_of_region.append(cv2.pyrDown(levels_of_region[-1]))
        coarse, small = levels_of_region[levels], pyramid[levels]
        if coarse.shape[0] < small.shape[0] or coarse.shape[1] < small.shape[1]:
            return self._lost(k)
        scores = cv2.matchTemplate(coarse, small, cv2.TM_CCOEFF_NORMED)
        _, _, _, (bx, by) = cv2.minMaxLoc(scores)
        # Fine: down the pyramid, a few pixels around the peak of the level above at each
        # level, to the level where the template is at most FINE_TEMPLATE_PX: a pixel there
        # spans about the angle a full-resolution pixel does at the shortest focal lengths, so
        # the angular precision stays and the cost does not grow with the focal length.
        finest = min(levels, max(0, math.ceil(math.log2(size / FINE_TEMPLATE_PX))))
        fx0 = fy0 = 0
        for level in range(levels - 1, finest - 1, -1):
            at, template_l = levels_of_region[level], pyramid[level]
            th, tw = template_l.shape
            guess_x, guess_y = 2 * (fx0 + bx), 2 * (fy0 + by)
            fx0 = max(0, guess_x - REFINE_RADIUS_PX)
            fy0 = max(0, guess_y - REFINE_RADIUS_PX)
            fx1 = min(at.shape[1] - tw, guess_x + REFINE_RADIUS_PX)
            fy1 = min(at.shape[0] - th, guess_y + REFINE_RADIUS_PX)
            if fx1 < fx0 or fy1 < fy0:
                return self._lost(k)
            scores = cv2.matchTemplate(at[fy0:fy1 + th, fx0:fx1 + tw], template_l,
                                       cv2.TM_CCOEFF_NORMED)
            _, _, _, (bx, by) = cv2.minMaxLoc(scores)
        score = float(scores[by, bx])
        sx, sy = _subpixel(scores, bx, by)
        # A pixel of level `finest` is centred on full-resolution pixel 2^finest times its index.
        u = float(rx0 + 2**finest * (fx0 + sx) + (size - 1) / 2.0)
        v = float(ry0 + 2**finest * (fy0 + sy) + (size - 1) / 2.0)
        if score < self.score_threshold:
            return self._lost(k, score)
        return Detection(u_px=u, v_px=v, score=float(score), lost=False, visual_error_deg=0.0)

    def _lost(self, k: Intrinsics, score: float = 0.0) -> Detection:
        self.last = None  # search the whole field next time
        return Detection(u_px=k.cx_px, v_px=k.cy_px, score=float(score), lost=True,
                         visual_error_deg=0.0)


def visual_error(found: Detection, meta: CameraField, arrived_s: float, processing_s: float,
                 latency_s: float) -> VisionError:
    """The message for one field, due for publication `latency_s` after its exposure began
    (its stamp is that due time; its seq is set when it is published). The exposure began,
    on the vision clock, one exposure time plus the world's stated readout before the
    field arrived (as a frame grabber knows a field's timing from the video signal)."""
    exposure_s = arrived_s - meta.readout_s - (meta.exposure_end_s - meta.exposure_start_s)
    return VisionError(stamp_s=exposure_s + latency_s, seq=-1,
                       visual_error_deg=found.visual_error_deg, score=found.score,
                       lost=found.lost, exposure_s=exposure_s, processing_s=processing_s,
                       field_seq=meta.seq, focal_mm=meta.focal_mm, u_px=found.u_px)


# A visual error published this much after it was due counts as late (the matcher ran past
# the latency).
LATE_S = 0.002


@dataclass(frozen=True, slots=True)
class Found:
    """What the matcher made of one field."""

    meta: CameraField
    detection: Detection
    arrived_s: float  # the vision clock


class VisionLoop:
    """The vision server over a Bus, the same in both runners: `find` reads a field that
    arrived (BadField for one vision cannot use) and matches it; `message` is the visual
    error it gives, due `latency_s` after its exposure began; `publish` sends it when due,
    numbered in publication order (so a receiver's gap count means loss). `on_arrival` is
    called as each field arrives."""

    def __init__(self, bus: Bus, keys: Keys, tracker: TargetTracker, *, latency_s: float,
                 on_arrival: Callable[[], None] | None = None) -> None:
        self.bus, self.keys, self.tracker, self.latency_s = bus, keys, tracker, latency_s
        self.fields = bus.take(keys.world_field, bytes, on_arrival=on_arrival)
        self._seq = Sequences()
        self.processed = 0
        self.late = 0
        self.skipped = 0  # fields that came and gave no visual error (`skip`)
        # Each field's age at arrival (services/timing.py; `publish_status` says it).
        self.world_to_vision = DurationCounter()
        self.arrived = 0

    def find(self, received: Received[bytes]) -> Found:
        meta, image = read_field(received.message, received.attachment, self.tracker.optics)
        # Published at the end of its exposure plus its readout (the world's clock).
        self.world_to_vision.add(received.received_s - (meta.stamp_s + meta.readout_s))
        self.arrived += 1
        detection = self.tracker.find(image, meta.focal_mm)
        self.processed += 1
        return Found(meta, detection, received.received_s)

    def skip(self) -> None:
        """Count a field that came but gives no visual error (the matcher behind, or a field
        vision cannot use): a visual error the head never gets, judged as a dropped field."""
        self.skipped += 1

    def message(self, found: Found, processing_s: float) -> VisionError:
        return visual_error(found.detection, found.meta, found.arrived_s, processing_s,
                            self.latency_s)

    def status(self, now_s: float, clock: ClockSetting) -> VisionStatus:
        """Vision's timing since it started (the next VisionStatus of vision/status)."""
        return VisionStatus(stamp_s=now_s, seq=self._seq.next(self.keys.vision_status),
                            fields=self.arrived,
                            world_to_vision=self.world_to_vision.snapshot(), clock=clock,
                            skipped=self.skipped, late=self.late)

    def publish_status(self, now_s: float, clock: ClockSetting) -> None:
        self.bus.publish(self.keys.vision_status, self.status(now_s, clock))

    def publish(self, message: VisionError, now_s: float) -> None:
        if now_s - message.stamp_s > LATE_S:
            self.late += 1
        key = self.keys.vision_error
        self.bus.publish(key, msgspec.structs.replace(
            message, seq=self._seq.next(key), stamp_s=max(now_s, message.stamp_s)))
