"""Camera fields: two renderers behind one interface, and the exposure that averages them.

- `ProjectionRenderer` (ours, always available): the target's texture warped into the image
  by the homography of the plate as the true camera sees it (OpenCV), over a uniform
  background. The texture is pre-filtered (an image pyramid) to the scale it is seen at, so
  that a short focal length does not alias it.
- `SapienRenderer`: SAPIEN's own renderer of the whole scene (the arms, the head, the
  textured plate, a uniform backdrop), where a Vulkan device exists (Mesa >= 25's lavapipe
  on a CPU: scripts/setup installs it where it can). The reference the projection renderer
  is tested against; far too slow on a CPU for live fields (sim/render_cost.py measures it).

`expose` renders the sub-steps of one exposure and averages them, so fast motion blurs as on
a real CCD, then adds seeded sensor noise and quantizes to mono8. A renderer whose sub-steps
are costly (SAPIEN's on a CPU) may render them further apart (`blur_step_px`): each then
stands for its share of the exposure, swept in the image along the target's motion over it.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import subprocess
import sys
from collections.abc import Sequence
from typing import TYPE_CHECKING, Any, Protocol

import cv2
import numpy as np
import numpy.typing as npt

from sim.camera import Intrinsics, project
from sim.urdf import ASSETS

if TYPE_CHECKING:
    from sim.scene import FixationScene

FloatArray = npt.NDArray[np.float64]
Image = npt.NDArray[np.float32]
Mono8 = npt.NDArray[np.uint8]
BACKGROUND_LEVEL = 120.0
RENDERERS = ("projection", "sapien")  # what a virtual world's fields can be drawn with


# A part of the field: (x0, y0, x1, y1), x1 and y1 past its last column and row.
Box = tuple[int, int, int, int]


class Renderer(Protocol):
    """Renders the scene as the camera at `camera_pose` sees it, in grey levels (0-255),
    adding the image into `total` (so an exposure sums its sub-steps without copies)."""

    name: str
    blur_step_px: float  # sub-steps this far apart in the image at most (see exposure_plan)
    background_level: float  # the grey level of the uniform backdrop

    def render_into(self, total: Image, camera_pose: FloatArray, target_pose: FloatArray,
                    k: Intrinsics, *, background: bool = True) -> Box | None:
        """Without `background`, add only the image's difference from background_level
        (an exposure adds the backdrop once, not once a sub-step). Returns the box outside
        which that difference is zero (None: zero everywhere)."""
        ...

    def settings(self) -> dict[str, object]:
        """What draws the fields (its name first), for a session's metadata."""
        ...


def render(renderer: Renderer, camera_pose: FloatArray, target_pose: FloatArray,
           k: Intrinsics) -> Image:
    """One noiseless instant, as a float image."""
    image = np.zeros((k.height_px, k.width_px), np.float32)
    renderer.render_into(image, camera_pose, target_pose, k)
    return image


def load_texture() -> Mono8:
    texture = cv2.imread(str(ASSETS / "target.png"), cv2.IMREAD_GRAYSCALE)
    if texture is None:
        raise FileNotFoundError(f"target texture missing: {ASSETS / 'target.png'}")
    return np.asarray(texture, dtype=np.uint8)


def plate_corners(target_pose: FloatArray, plate_size_m: float) -> FloatArray:
    """World points of the plate's corners, in the texture's order: top-left, top-right,
    bottom-right, bottom-left as the camera sees the plate (plate x right, y up)."""
    half = plate_size_m / 2.0
    local = np.array([[-half, half, 0.0], [half, half, 0.0], [half, -half, 0.0],
                      [-half, -half, 0.0]])
    return np.asarray(local @ target_pose[:3, :3].T + target_pose[:3, 3])


class ProjectionRenderer:
    """The target plate drawn by its exact projective warp (a plane's homography)."""

    name = "projection"

    def __init__(self, texture: Mono8, plate_size_m: float,
                 background_level: float = BACKGROUND_LEVEL) -> None:
        self.blur_step_px = BLUR_STEP_PX
        self.plate_size_m = plate_size_m
        self.background_level = background_level
        self._pyramid: list[Any] = [texture]
        while min(self._pyramid[-1].shape) > 8:
            self._pyramid.append(cv2.pyrDown(self._pyramid[-1]))
        # Each level less the background: a warp draws the plate's difference from it
        # straight into a patch of zeros (what a sub-step adds is only where the plate is).
        self._pyramid = [level.astype(np.float32) - np.float32(background_level)
                         for level in self._pyramid]

    def settings(self) -> dict[str, object]:
        return {"renderer": self.name, "blur_step_px": self.blur_step_px}

    def render_into(self, total: Image, camera_pose: FloatArray, target_pose: FloatArray,
                    k: Intrinsics, *, background: bool = True) -> Box | None:
        if background:
            total += self.background_level
        corners = plate_corners(target_pose, self.plate_size_m)
        in_camera = (corners - camera_pose[:3, 3]) @ camera_pose[:3, :3]
        facing = float(np.dot(camera_pose[:3, 3] - target_pose[:3, 3], target_pose[:3, 2]))
        if np.any(in_camera[:, 0] <= 1e-3) or facing <= 0:
            return None  # behind the camera, or seen from the back
        dst = project(corners, camera_pose, k)
        x0, y0 = np.floor(dst.min(axis=0)).astype(int) - 1
        x1, y1 = np.ceil(dst.max(axis=0)).astype(int) + 2
        x0, y0 = max(x0, 0), max(y0, 0)
        x1, y1 = min(x1, k.width_px), min(y1, k.height_px)
        if x1 <= x0 or y1 <= y0:
            return None  # outside the field of view
        level = self._level(dst)
        texture = self._pyramid[level]
        # pyrDown centres a level's pixel j on pixel 2j of the level above, so the plate's
        # edges (-0.5 and n - 0.5 in the full texture's pixels) lie at (-0.5) / 2^level and
        # (n - 0.5) / 2^level in this level's (taking -0.5 and n_level - 0.5 drew a coarse
        # level a fraction of a texel right of and below where SAPIEN's mipmaps put it).
        scale = 2.0**level
        n = self._pyramid[0].shape[0]
        lo, hi = -0.5 / scale, (n - 0.5) / scale
        src = np.array([[lo, lo], [hi, lo], [hi, hi], [lo, hi]], np.float32)
        h = cv2.getPerspectiveTransform(src, (dst - [x0, y0]).astype(np.float32))
        patch = np.zeros((y1 - y0, x1 - x0), np.float32)
        cv2.warpPerspective(texture, h, (x1 - x0, y1 - y0), dst=patch,
                            flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_TRANSPARENT)
        total[y0:y1, x0:x1] += patch
        return x0, y0, x1, y1

    def _level(self, dst: FloatArray) -> int:
        """The coarsest pyramid level that still has a texel for every image pixel (so the
        bilinear warp minifies by less than 2, and never magnifies a coarse level)."""
        # (in plain floats: as numpy's norm sums the squares, for a quarter of its cost)
        corners = dst.tolist()
        edge_px = max(math.sqrt((x1 - x0) * (x1 - x0) + (y1 - y0) * (y1 - y0))
                      for (x0, y0), (x1, y1) in zip(corners, corners[1:] + corners[:1],
                                                    strict=True))
        level = 0
        while (level + 1 < len(self._pyramid)
               and self._pyramid[level + 1].shape[0] >= edge_px):
            level += 1
        return level


@functools.cache
def vulkan_device_available() -> bool:
    """Whether SAPIEN can create a render system here. Probed in a child process: a failed
    attempt can abort the process that made it."""
    probe = "import sapien, sys; sapien.render.RenderSystem(); sys.exit(0)"
    try:
        done = subprocess.run([sys.executable, "-c", probe], capture_output=True, timeout=60)
    except (OSError, subprocess.TimeoutExpired):
        return False
    return done.returncode == 0


# SAPIEN's shaders write pow(colour, 1/2.2) (vulkan_shader/*/composite0.frag, gbuffer.frag):
# undone on the way out, so that a texel of grey g under the unit ambient light reads g, as in
# the projection renderer (and the backdrop the same BACKGROUND_LEVEL).
SAPIEN_GAMMA = 2.2
SAPIEN_SHADERS = ("default", "minimal")
# The URDF's plate is a 2 mm box about the target frame (sim/urdf.py), in front of the
# flange, whose face lies in the target frame's plane: the texture goes on the box's face.
# (In that plane it fought the flange's face for depth, in wedges.)
PLATE_FACE_M = 0.001


class SapienRenderer:
    """SAPIEN's renderer: a camera on the head, the textured plate where the target is.

    Lighting is fixed: a unit white ambient light and no other (every surface shows its own
    colour; the plate's grey levels are the texture's). The URDF's plate is an untextured
    grey box (the physics and the other renderer need only its pose), which hid the texture:
    it is hidden here, and a textured plane drawn on its face (PLATE_FACE_M in front of the
    target frame; the projection renderer draws the plate in that frame's plane, 1 mm
    further, a 0.07 % difference in scale at 1.34 m)."""

    name = "sapien"

    def __init__(self, scene: FixationScene, width_px: int, height_px: int,
                 background_level: float = BACKGROUND_LEVEL, shader: str = "default",
                 blur_step_px: float | None = None, window_margin_deg: float | None = None
                 ) -> None:
        import sapien

        if shader not in SAPIEN_SHADERS:
            raise ValueError(f"SAPIEN shader {shader!r}: one of {', '.join(SAPIEN_SHADERS)}")
        self._sapien = sapien
        self._scene = scene.scene
        self.shader = shader
        self.blur_step_px = BLUR_STEP_PX if blur_step_px is None else blur_step_px
        # Render only a window about the plate (None: the whole field): the plate's own size
        # plus this margin on each side, which covers what the matcher reads when it tracks
        # (its search window about the last position: services/vision/core.py). The rest of
        # the field is the backdrop's grey.
        self.window_margin_deg = window_margin_deg
        self.background_level = background_level
        self._plate_size_m = scene.layout.plate_size_m
        self._scene.set_ambient_light([1.0, 1.0, 1.0])
        for body in scene.target_entity().get_components():
            if isinstance(body, sapien.render.RenderBodyComponent):
                body.visibility = 0.0
        material = sapien.render.RenderMaterial(base_color=[1.0, 1.0, 1.0, 1.0])
        # The texture as RGBA (a grey PNG loads into the red channel alone, a dark red plate),
        # transposed (a plane primitive's u runs along its z axis, v along its y), mipmapped
        # as the projection renderer's pyramid is, and clamped at its edges.
        texture = load_texture().T
        rgba = np.dstack([texture, texture, texture, np.full_like(texture, 255)])
        levels = int(math.log2(max(texture.shape))) + 1
        material.base_color_texture = sapien.render.RenderTexture2D(
            np.ascontiguousarray(rgba), "R8G8B8A8Unorm", mipmap_levels=levels,
            filter_mode="linear", address_mode="edge", srgb=False)
        half = scene.layout.plate_size_m / 2.0
        # A plane primitive lies in its local y-z plane with its normal along +x.
        body = sapien.render.RenderBodyComponent()
        body.attach(sapien.render.RenderShapePlane([1.0, half, half], material))
        self._plate = sapien.Entity()
        self._plate.add_component(body)
        self._scene.add_entity(self._plate)
        grey = background_level / 255.0
        backdrop = sapien.render.RenderBodyComponent()
        backdrop.attach(sapien.render.RenderShapePlane(
            [1.0, 50.0, 50.0], sapien.render.RenderMaterial(base_color=[grey, grey, grey, 1.0])))
        self._backdrop = sapien.Entity()
        self._backdrop.add_component(backdrop)
        self._scene.add_entity(self._backdrop)
        # One camera per picture size (SAPIEN's size is fixed when a camera is made).
        self._cameras: dict[tuple[int, int], Any] = {}
        self._camera_entity = sapien.Entity()
        self._scene.add_entity(self._camera_entity)
        self._camera_for(width_px, height_px)
        # Plate frame (x right, y up, z toward the camera) -> plane frame (normal +x).
        self._plate_to_plane = np.array([[0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0],
                                         [1.0, 0.0, 0.0, PLATE_FACE_M], [0.0, 0.0, 0.0, 1.0]])
        self._luma = np.array([0.299, 0.587, 0.114], np.float32)

    def settings(self) -> dict[str, object]:
        """What drew the fields, for a session's metadata."""
        return {"renderer": self.name, "shader": self.shader, "blur_step_px": self.blur_step_px,
                "window_margin_deg": self.window_margin_deg}

    def _camera_for(self, width_px: int, height_px: int) -> Any:
        camera = self._cameras.get((width_px, height_px))
        if camera is None:
            self._sapien.render.set_camera_shader_dir(self.shader)  # (another may have set it)
            camera = self._sapien.render.RenderCameraComponent(width_px, height_px)
            camera.near, camera.far = 0.05, 100.0
            self._camera_entity.add_component(camera)
            self._cameras[(width_px, height_px)] = camera
        return camera

    def window(self, camera_pose: FloatArray, target_pose: FloatArray, k: Intrinsics
               ) -> tuple[int, int, int, int]:
        """The part of the field rendered (x0, y0, width, height): all of it, or a window
        about the plate's centre whose size depends only on the focal length and distance
        (rounded up to 32 px, so that a run needs few camera sizes)."""
        if self.window_margin_deg is None:
            return 0, 0, k.width_px, k.height_px
        distance_m = float(np.linalg.norm(target_pose[:3, 3] - camera_pose[:3, 3]))
        half_px = (self._plate_size_m / distance_m * k.fx_px / 2.0
                   + math.radians(self.window_margin_deg) * k.fx_px)
        side = 32 * math.ceil(2.0 * half_px / 32)
        width, height = min(side, k.width_px), min(side, k.height_px)
        ahead = np.dot(target_pose[:3, 3] - camera_pose[:3, 3], camera_pose[:3, 0]) > 0
        u, v = target_centre_px(target_pose, camera_pose, k) if ahead else (k.cx_px, k.cy_px)
        x0 = int(np.clip(round(u - width / 2.0), 0, k.width_px - width))
        y0 = int(np.clip(round(v - height / 2.0), 0, k.height_px - height))
        return x0, y0, width, height

    def render_into(self, total: Image, camera_pose: FloatArray, target_pose: FloatArray,
                    k: Intrinsics, *, background: bool = True) -> Box | None:
        pose = self._sapien.Pose
        self._plate.set_pose(pose(target_pose @ self._plate_to_plane))
        behind = np.eye(4)
        behind[:3, :3] = camera_pose[:3, :3]
        behind[:3, 3] = camera_pose[:3, 3] + camera_pose[:3, 0] * 20.0
        self._backdrop.set_pose(pose(behind @ np.diag([-1.0, -1.0, 1.0, 1.0])))
        self._camera_entity.set_pose(pose(camera_pose))
        x0, y0, width, height = self.window(camera_pose, target_pose, k)
        camera = self._camera_for(width, height)
        camera.set_focal_lengths(k.fx_px, k.fy_px)
        # SAPIEN's principal point is in continuous image coordinates (pixel i spans [i, i+1),
        # its centre at i + 0.5); ours puts pixel centres at integers (sim/camera.py). Given
        # ours unchanged, its image sat half a pixel up and left. A window moves it by its
        # corner.
        camera.set_principal_point(k.cx_px + 0.5 - x0, k.cy_px + 0.5 - y0)
        self._scene.update_render()
        camera.take_picture()
        rgb = np.asarray(camera.get_picture("Color"), dtype=np.float32)[..., :3]
        linear = np.power(np.clip(rgb, 0.0, 1.0), SAPIEN_GAMMA)
        grey = (linear @ self._luma) * 255.0
        if (width, height) == (k.width_px, k.height_px):
            total += grey if background else grey - self.background_level
        else:
            if background:
                total += self.background_level
            total[y0:y0 + height, x0:x0 + width] += grey - self.background_level
        return x0, y0, x0 + width, y0 + height


class SensorNoise:
    """Gaussian read noise, drawn from a seeded bank: a few frames of unit normal noise,
    larger than the image, of which each field takes a window at a random frame and offset.
    Drawing 300,000 normals per field would cost 3 ms, a fifth of the field period."""

    FRAMES = 8
    PAD_PX = 64

    def __init__(self, rng: np.random.Generator, height_px: int, width_px: int) -> None:
        self.rng = rng
        self.shape = (height_px, width_px)
        self._bank = rng.standard_normal(
            (self.FRAMES, height_px + self.PAD_PX, width_px + self.PAD_PX), dtype=np.float32)
        # The bank times the noise level, made once per level: a field then adds its window
        # in one pass (the same float32 products as scaling each window).
        self._scaled: tuple[float, Image] | None = None

    def add_to(self, total: Image, noise_dn: float) -> None:
        frame = int(self.rng.integers(self.FRAMES))
        dy, dx = (int(v) for v in self.rng.integers(self.PAD_PX + 1, size=2))
        h, w = self.shape
        if self._scaled is None or self._scaled[0] != noise_dn:
            self._scaled = (noise_dn, np.multiply(self._bank, noise_dn, dtype=np.float32))
        total += self._scaled[1][frame, dy:dy + h, dx:dx + w]


# The sub-steps of an exposure are rendered at least this close together in the image (in
# pixels the target moves): finer steps would not change the blur.
BLUR_STEP_PX = 1.0


def blur_samples(samples: Sequence[tuple[FloatArray, FloatArray]], k: Intrinsics,
                 step_px: float = BLUR_STEP_PX) -> list[int]:
    """The indices of the sub-steps worth rendering: evenly spaced ones, one per `step_px`
    the target moves in the image over the exposure (all of them at most); a still target is
    rendered once."""
    first, last = samples[0], samples[-1]
    moved_px = float(np.linalg.norm(target_centre_px(last[1], last[0], k)
                                    - target_centre_px(first[1], first[0], k)))
    count = min(len(samples), max(1, math.ceil(moved_px / step_px) + 1))
    if count == len(samples):
        return list(range(len(samples)))
    return [int(i) for i in np.rint(np.linspace(0, len(samples) - 1, count))]


@dataclasses.dataclass(frozen=True, slots=True)
class SubStep:
    """A sub-step rendered: the sample drawn, its share of the exposure, and the sweep that
    spreads it over the samples it stands for (None: it stands for itself)."""

    index: int
    weight: float
    sweep: Image | None = None
    anchor: tuple[int, int] = (0, 0)  # the sweep kernel's origin, (x, y)


def exposure_plan(samples: Sequence[tuple[FloatArray, FloatArray]], k: Intrinsics,
                  step_px: float = BLUR_STEP_PX) -> list[SubStep]:
    """What `expose` renders. Sub-steps up to BLUR_STEP_PX apart (blur_samples) are averaged
    as they are. Further apart, the samples are split in runs of neighbours, each rendered at
    its middle sample and swept (a kernel of the shifts, bilinear) to where the target is in
    the image at each of its samples: exact where the run's motion in the image is a shift
    (the head's pan, the target's arc over a few pixels)."""
    picks = blur_samples(samples, k, max(step_px, BLUR_STEP_PX))
    if step_px <= BLUR_STEP_PX or len(picks) == len(samples):
        return [SubStep(i, 1.0 / len(picks)) for i in picks]
    centres = np.array([target_centre_px(t, c, k) for c, t in samples])
    plan = []
    for run in np.array_split(np.arange(len(samples)), len(picks)):
        middle = int(run[len(run) // 2])
        shifts = centres[run] - centres[middle]
        low = np.floor(shifts.min(axis=0)).astype(int)
        high = np.floor(shifts.max(axis=0)).astype(int) + 1
        size = high - low + 1
        kernel = np.zeros((size[1], size[0]), np.float32)
        for sx, sy in shifts:
            fx, fy = sx - math.floor(sx), sy - math.floor(sy)
            x, y = math.floor(sx) - low[0], math.floor(sy) - low[1]
            kernel[y, x] += (1 - fx) * (1 - fy)
            kernel[y, x + 1] += fx * (1 - fy)
            kernel[y + 1, x] += (1 - fx) * fy
            kernel[y + 1, x + 1] += fx * fy
        kernel /= kernel.sum()
        # cv2.filter2D correlates: out(p) = sum kernel(q) in(p + q - anchor); a shift s needs
        # in(p - s), so the kernel is flipped about its origin.
        flipped = np.ascontiguousarray(kernel[::-1, ::-1])
        anchor = (int(high[0]), int(high[1]))
        plan.append(SubStep(middle, len(run) / len(samples), flipped, anchor))
    return plan


def expose(renderer: Renderer, samples: Sequence[tuple[FloatArray, FloatArray]],
           k: Intrinsics, *, noise_dn: float, noise: SensorNoise | None) -> Mono8:
    """One field: the mean of the sub-step renders over the exposure (as many as the motion
    and the renderer's blur_step_px need, see exposure_plan), plus Gaussian sensor noise of
    `noise_dn` grey levels (seeded, so a seed gives the same frames)."""
    if not samples:
        raise ValueError("an exposure needs at least one sub-step")
    total = np.zeros((k.height_px, k.width_px), np.float32)
    plan = exposure_plan(samples, k, renderer.blur_step_px)
    swept = np.zeros_like(total) if any(s.sweep is not None for s in plan) else None
    # The sub-steps add their difference from the uniform backdrop, which is added once.
    for step in plan:
        camera_pose, target_pose = samples[step.index]
        if step.sweep is None or swept is None:
            renderer.render_into(total, camera_pose, target_pose, k, background=False)
            continue
        box = renderer.render_into(swept, camera_pose, target_pose, k, background=False)
        if box is None:
            continue
        # Swept only about what was drawn (zero elsewhere), by the kernel's reach: the same
        # as sweeping the whole field, at the plate's cost.
        x0, y0, x1, y1 = box
        reach_y, reach_x = step.sweep.shape
        x0, y0 = max(x0 - reach_x, 0), max(y0 - reach_y, 0)
        x1, y1 = min(x1 + reach_x, k.width_px), min(y1 + reach_y, k.height_px)
        drawn = swept[y0:y1, x0:x1]
        total[y0:y1, x0:x1] += cv2.filter2D(
            drawn, -1, step.sweep, anchor=step.anchor,
            borderType=cv2.BORDER_REPLICATE) * (step.weight * len(plan))
        drawn.fill(0.0)
    total /= len(plan)
    total += renderer.background_level
    if noise_dn > 0 and noise is not None:
        noise.add_to(total, noise_dn)
    # OpenCV rounds to nearest and saturates at 255 in one pass, 15x faster than numpy's
    # rint+cast; it takes absolute values, so negatives are clipped to 0 first.
    np.maximum(total, 0.0, out=total)
    return np.asarray(cv2.convertScaleAbs(total), dtype=np.uint8)


def target_centre_px(target_pose: FloatArray, camera_pose: FloatArray, k: Intrinsics
                     ) -> FloatArray:
    """Where the pinhole model puts the plate's centre in the image."""
    return np.asarray(project(target_pose[:3, 3], camera_pose, k)[0])

