"""expose draws, and adds noise to, only where the plate is, and the projection renderer
computes its geometry in plain floats and in stacked products: the same fields to the bit
as the straightforward full-field formula (kept here as the reference), over random poses,
motions (swept and not), noise levels, and plates partly or wholly out of the field."""

from __future__ import annotations

import math
from collections.abc import Sequence

import cv2
import numpy as np
import pytest

from protocol.messages import Optics
from sim.camera import Intrinsics, intrinsics, project
from sim.render import (
    Box,
    FloatArray,
    Image,
    ProjectionRenderer,
    SensorNoise,
    blur_samples,
    expose,
    exposure_plan,
    load_texture,
    plate_corners,
)
from sim.world import SimWorld

OPTICS = Optics()
Poses = list[tuple[np.ndarray, np.ndarray]]


def reference_render_into(renderer: ProjectionRenderer, total: np.ndarray, camera: np.ndarray,
                          target: np.ndarray, k: Intrinsics) -> None:
    """ProjectionRenderer.render_into (without the background) as it was first written."""
    corners = plate_corners(target, renderer.plate_size_m)
    in_camera = (corners - camera[:3, 3]) @ camera[:3, :3]
    facing = float(np.dot(camera[:3, 3] - target[:3, 3], target[:3, 2]))
    if np.any(in_camera[:, 0] <= 1e-3) or facing <= 0:
        return
    dst = project(corners, camera, k)
    x0, y0 = np.floor(dst.min(axis=0)).astype(int) - 1
    x1, y1 = np.ceil(dst.max(axis=0)).astype(int) + 2
    x0, y0 = max(x0, 0), max(y0, 0)
    x1, y1 = min(x1, k.width_px), min(y1, k.height_px)
    if x1 <= x0 or y1 <= y0:
        return
    edge_px = max(np.linalg.norm(dst - np.roll(dst, -1, axis=0), axis=1))
    pyramid = renderer._pyramid
    level = 0
    while level + 1 < len(pyramid) and pyramid[level + 1].shape[0] >= edge_px:
        level += 1
    n = pyramid[0].shape[0]
    lo, hi = -0.5 / 2.0**level, (n - 0.5) / 2.0**level
    src = np.array([[lo, lo], [hi, lo], [hi, hi], [lo, hi]], np.float32)
    h = cv2.getPerspectiveTransform(src, (dst - [x0, y0]).astype(np.float32))
    patch = np.zeros((y1 - y0, x1 - x0), np.float32)
    cv2.warpPerspective(pyramid[level], h, (x1 - x0, y1 - y0), dst=patch,
                        flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_TRANSPARENT)
    total[y0:y1, x0:x1] += patch


def reference_blur_samples(samples: Poses, k: Intrinsics, step_px: float) -> list[int]:
    first, last = samples[0], samples[-1]
    moved_px = float(np.linalg.norm(project(last[1][:3, 3], last[0], k)[0]
                                    - project(first[1][:3, 3], first[0], k)[0]))
    count = min(len(samples), max(1, math.ceil(moved_px / step_px) + 1))
    if count == len(samples):
        return list(range(len(samples)))
    return [int(i) for i in np.rint(np.linspace(0, len(samples) - 1, count))]


class ReferenceNoise:
    """SensorNoise's bank and draws, as the formula has them: the same seeded generator."""

    def __init__(self, seed: int, height_px: int, width_px: int) -> None:
        self.rng = np.random.default_rng(seed)
        pad = SensorNoise.PAD_PX
        self.bank = self.rng.standard_normal((SensorNoise.FRAMES, height_px + pad,
                                              width_px + pad), dtype=np.float32)

    def window(self, noise_dn: float, height_px: int, width_px: int) -> np.ndarray:
        frame = int(self.rng.integers(SensorNoise.FRAMES))
        dy, dx = (int(v) for v in self.rng.integers(SensorNoise.PAD_PX + 1, size=2))
        return np.asarray(self.bank[frame, dy:dy + height_px, dx:dx + width_px] * noise_dn)


def reference_expose(renderer: ProjectionRenderer | PatternRenderer, samples: Poses,
                     k: Intrinsics, noise_dn: float, noise: ReferenceNoise | None
                     ) -> np.ndarray:
    """The field: every sub-step over the whole field, swept over the whole field, the
    mean, the backdrop and the noise added to all of it, clipped and quantized."""
    def draw(total: np.ndarray, camera: np.ndarray, target: np.ndarray) -> None:
        if isinstance(renderer, ProjectionRenderer):
            reference_render_into(renderer, total, camera, target, k)
        else:
            renderer.render_into(total, camera, target, k, background=False)

    total = np.zeros((k.height_px, k.width_px), np.float32)
    plan = exposure_plan(samples, k, renderer.blur_step_px)
    for step in plan:
        if step.sweep is None:
            draw(total, *samples[step.index])
            continue
        swept = np.zeros_like(total)
        draw(swept, *samples[step.index])
        total += cv2.filter2D(swept, -1, step.sweep, anchor=step.anchor,
                              borderType=cv2.BORDER_REPLICATE) * (step.weight * len(plan))
    total /= len(plan)
    total += renderer.background_level
    if noise_dn > 0 and noise is not None:
        total += noise.window(noise_dn, k.height_px, k.width_px)
    np.maximum(total, 0.0, out=total)
    return np.asarray(cv2.convertScaleAbs(total))


class PatternRenderer:
    """Adds a pose-seeded random pattern (-300 to +300 grey levels) in a pose-seeded box,
    from one pixel to the whole field, or nothing: expose's sums, means, noise and
    saturation wherever a renderer may draw. Raises on the pose `fail_at` (a render that
    fails part-way through a field)."""

    name = "pattern"

    def __init__(self, background_level: float, blur_step_px: float = 1.0) -> None:
        self.background_level = background_level
        self.blur_step_px = blur_step_px
        self.fail_at: float | None = None

    def settings(self) -> dict[str, object]:
        return {"renderer": self.name}

    def render_into(self, total: Image, camera_pose: FloatArray, target_pose: FloatArray,
                    k: Intrinsics, *, background: bool = True) -> Box | None:
        if background:
            total += self.background_level
        seed = int.from_bytes(np.ascontiguousarray(target_pose[:3, 3]).tobytes()[:8], "little")
        rng = np.random.default_rng(seed)
        kind = int(rng.integers(5))
        if kind == 0:
            return None
        if kind == 1:
            x0, y0, x1, y1 = 0, 0, k.width_px, k.height_px
        elif kind == 2:
            x0, y0 = int(rng.integers(k.width_px)), int(rng.integers(k.height_px))
            x1, y1 = x0 + 1, y0 + 1
        else:
            x0, x1 = sorted(int(v) for v in rng.integers(0, k.width_px + 1, size=2))
            y0, y1 = sorted(int(v) for v in rng.integers(0, k.height_px + 1, size=2))
            x1, y1 = max(x1, x0 + 1), max(y1, y0 + 1)
        total[y0:y1, x0:x1] += rng.uniform(-300, 300, (y1 - y0, x1 - x0)).astype(np.float32)
        if self.fail_at is not None and target_pose[0, 3] == self.fail_at:
            raise RuntimeError("this render fails")
        return x0, y0, x1, y1

    def render_sum_into(self, total: Image, poses: Sequence[tuple[FloatArray, FloatArray]],
                        k: Intrinsics) -> Box | None:
        boxes = [self.render_into(total, camera, target, k, background=False)
                 for camera, target in poses]
        drawn = [box for box in boxes if box is not None]
        if not drawn:
            return None
        return (min(b[0] for b in drawn), min(b[1] for b in drawn),
                max(b[2] for b in drawn), max(b[3] for b in drawn))


def rot_z(deg: float) -> np.ndarray:
    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    pose = np.eye(4)
    pose[:2, :2] = [[c, -s], [s, c]]
    return pose


def rot_y(deg: float) -> np.ndarray:
    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    pose = np.eye(4)
    pose[0, 0], pose[0, 2], pose[2, 0], pose[2, 2] = c, s, -s, c
    return pose


def random_exposure(rng: np.random.Generator, camera: np.ndarray, target: np.ndarray,
                    k: Intrinsics) -> Poses:
    """An exposure's poses: the camera panned to put the plate anywhere from the centre to
    well out of the field (now and then behind it, or the plate turned away), and panning
    through the exposure at up to 20 deg/s while the plate moves and turns a little."""
    half_fov_deg = math.degrees(math.atan(k.width_px / 2 / k.fx_px))
    pan_deg = float(rng.uniform(-1.4, 1.4)) * half_fov_deg
    turn = rot_y(180.0) if rng.random() < 0.05 else np.eye(4)  # seen from the back
    if rng.random() < 0.05:
        pan_deg += 180.0  # behind the camera
    tilt = rot_y(float(rng.uniform(-1.2, 1.2)) * half_fov_deg * 0.75)
    rate_dps = float(rng.choice([0.0, 0.3, 1.0, 3.0, 20.0]))
    drift_m = rng.normal(size=3) * float(rng.choice([0.0, 1e-4, 1e-3]))
    steps = int(rng.integers(1, 11))
    poses = []
    for i in range(steps):
        at = camera @ rot_z(pan_deg + rate_dps * i / 565.0) @ tilt
        moved = target @ turn @ rot_z(0.3 * i * float(rng.random() < 0.3))
        moved[:3, 3] += drift_m * i
        poses.append((at, moved))
    return poses


@pytest.fixture(scope="module")
def world() -> SimWorld:
    return SimWorld()


@pytest.mark.parametrize("blur_step_px", [1.0, 3.0])
def test_projection_fields_are_the_full_field_formulas(world: SimWorld,
                                                       blur_step_px: float) -> None:
    rng = np.random.default_rng(int(blur_step_px))
    renderer = ProjectionRenderer(load_texture(), world.scene.layout.plate_size_m)
    renderer.blur_step_px = blur_step_px  # (beyond 1 px: swept sub-steps, as SAPIEN's)
    ours = SensorNoise(np.random.default_rng(11), OPTICS.height_px, OPTICS.width_px)
    theirs = ReferenceNoise(11, OPTICS.height_px, OPTICS.width_px)
    camera, target = world.scene.camera_pose(), world.scene.target_pose()
    seen = {"inside": 0, "at an edge": 0, "out": 0}
    swept = 0
    for _ in range(150):
        k = intrinsics(OPTICS, float(rng.uniform(OPTICS.focal_min_mm, OPTICS.focal_max_mm)))
        samples = random_exposure(rng, camera, target, k)
        assert blur_samples(samples, k, blur_step_px) == reference_blur_samples(
            samples, k, blur_step_px)
        noise_dn = float(rng.choice([0.0, 2.0, 2.0, 2.0, 7.5]))
        field = expose(renderer, samples, k, noise_dn=noise_dn, noise=ours)
        expected = reference_expose(renderer, samples, k, noise_dn, theirs)
        assert field.dtype == np.uint8 and np.array_equal(field, expected)
        # (what the cases were: the plate's box, and whether sub-steps were swept)
        box = renderer.render_into(np.zeros((k.height_px, k.width_px), np.float32),
                                   *samples[0], k, background=False)
        at_edge = box is not None and (min(box[:2]) == 0 or box[2] == k.width_px
                                       or box[3] == k.height_px)
        seen["out" if box is None else "at an edge" if at_edge else "inside"] += 1
        swept += any(step.sweep is not None for step in exposure_plan(samples, k, blur_step_px))
    assert min(seen.values()) >= 15, seen
    assert swept > 40 if blur_step_px > 1 else swept == 0


def test_fields_of_any_box_are_the_full_field_formulas() -> None:
    # Boxes of one pixel to the whole field, means of 1 to 10 sub-steps that saturate both
    # ways, another backdrop level, the noise's level changing from field to field, and a
    # render that fails part-way through a field: the next fields are still the formula's.
    rng = np.random.default_rng(5)
    k = intrinsics(OPTICS, 50.0)
    renderer = PatternRenderer(background_level=37.3)
    ours = SensorNoise(np.random.default_rng(2), OPTICS.height_px, OPTICS.width_px)
    theirs = ReferenceNoise(2, OPTICS.height_px, OPTICS.width_px)
    saturated = np.zeros(2, int)  # pixels at 0 and at 255
    for field_index in range(120):
        samples = []
        for _ in range(int(rng.integers(1, 11))):
            target = np.eye(4)  # (a metre or two ahead, far apart: every sub-step rendered)
            target[:3, 3] = rng.uniform([1.0, -1.0, -1.0], [2.0, 1.0, 1.0])
            samples.append((np.eye(4), target))
        noise_dn = float(rng.choice([0.0, 1.0, 3.0]))
        if field_index % 17 == 3:
            renderer.fail_at = float(samples[-1][1][0, 3])
            with pytest.raises(RuntimeError):
                expose(renderer, samples, k, noise_dn=noise_dn, noise=ours)
            renderer.fail_at = None
            continue
        field = expose(renderer, samples, k, noise_dn=noise_dn,
                       noise=None if field_index % 9 == 0 else ours)
        expected = reference_expose(renderer, samples, k, noise_dn,
                                    None if field_index % 9 == 0 else theirs)
        assert np.array_equal(field, expected)
        saturated += [(field == 0).sum(), (field == 255).sum()]
    assert saturated.min() > 10_000


def test_the_render_into_boxes_hold_what_they_drew(world: SimWorld) -> None:
    # render_into and render_sum_into draw the reference's sub-steps, and nothing outside the
    # boxes they return (what lets expose compute only there).
    rng = np.random.default_rng(9)
    renderer = ProjectionRenderer(load_texture(), world.scene.layout.plate_size_m)
    camera, target = world.scene.camera_pose(), world.scene.target_pose()
    for _ in range(60):
        k = intrinsics(OPTICS, float(rng.uniform(OPTICS.focal_min_mm, OPTICS.focal_max_mm)))
        samples = random_exposure(rng, camera, target, k)
        expected = np.zeros((k.height_px, k.width_px), np.float32)
        one_by_one = np.zeros_like(expected)
        for pose in samples:
            reference_render_into(renderer, expected, *pose, k)
            renderer.render_into(one_by_one, *pose, k, background=False)
            alone = np.zeros_like(expected)
            box = renderer.render_into(alone, *pose, k, background=False)
            inside = np.zeros(expected.shape, bool)
            if box is not None:
                inside[box[1]:box[3], box[0]:box[2]] = True
            assert not alone[~inside].any()
        together = np.zeros_like(expected)
        renderer.render_sum_into(together, samples, k)
        assert np.array_equal(one_by_one, expected) and np.array_equal(together, expected)
