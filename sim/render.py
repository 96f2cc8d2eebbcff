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
It computes only where the sub-steps drew: elsewhere a field is the backdrop plus its noise,
which the noise bank keeps quantized (the same bytes as the full-field sums).
"""

from __future__ import annotations

import dataclasses
import functools
import math
import subprocess
import sys
import threading
from collections.abc import Sequence
from typing import TYPE_CHECKING, Any, Protocol

import cv2
import numpy as np
import numpy.typing as npt

from sim.camera import Intrinsics, project_camera_floats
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

    def render_sum_into(self, total: Image, poses: Sequence[tuple[FloatArray, FloatArray]],
                        k: Intrinsics) -> Box | None:
        """Into `total`, zero on entry, the sum of the differences from background_level of
        the instants at these (camera, target) poses: the numbers render_into without the
        background gives, one after the other. Returns the box outside which it is zero."""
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


@functools.cache
def _plate_local(plate_size_m: float) -> FloatArray:
    """The plate's corners in its own frame (made once: a field draws them a few times)."""
    half = plate_size_m / 2.0
    local = np.array([[-half, half, 0.0], [half, half, 0.0], [half, -half, 0.0],
                      [-half, -half, 0.0]])
    local.flags.writeable = False
    return local


def plate_corners(target_pose: FloatArray, plate_size_m: float) -> FloatArray:
    """World points of the plate's corners, in the texture's order: top-left, top-right,
    bottom-right, bottom-left as the camera sees the plate (plate x right, y up)."""
    return np.asarray(_plate_local(plate_size_m) @ target_pose[:3, :3].T + target_pose[:3, 3])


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
        # pyrDown centres a level's pixel j on pixel 2j of the level above, so the plate's
        # edges (-0.5 and n - 0.5 in the full texture's pixels) lie at (-0.5) / 2^level and
        # (n - 0.5) / 2^level in this level's (taking -0.5 and n_level - 0.5 drew a coarse
        # level a fraction of a texel right of and below where SAPIEN's mipmaps put it).
        n = self._pyramid[0].shape[0]
        self._edges: list[npt.NDArray[np.float32]] = []
        for level in range(len(self._pyramid)):
            lo, hi = -0.5 / 2.0**level, (n - 0.5) / 2.0**level
            self._edges.append(np.array([[lo, lo], [hi, lo], [hi, hi], [lo, hi]], np.float32))

    def settings(self) -> dict[str, object]:
        return {"renderer": self.name, "blur_step_px": self.blur_step_px}

    def render_into(self, total: Image, camera_pose: FloatArray, target_pose: FloatArray,
                    k: Intrinsics, *, background: bool = True) -> Box | None:
        if background:
            total += self.background_level
        [(in_camera, facing)] = self._seen([(camera_pose, target_pose)])
        return self._warp_into(total, in_camera, facing, k, blank=False)

    def render_sum_into(self, total: Image, poses: Sequence[tuple[FloatArray, FloatArray]],
                        k: Intrinsics) -> Box | None:
        drawn: Box | None = None
        for in_camera, facing in self._seen(poses):
            # (the first drawn is drawn straight into the zeros: 0 + x is x)
            drawn = _union(drawn, self._warp_into(total, in_camera, facing, k,
                                                  blank=drawn is None))
        return drawn

    def _seen(self, poses: Sequence[tuple[FloatArray, FloatArray]]
              ) -> list[tuple[list[list[float]], float]]:
        """At each (camera, target) pose, the plate's corners in the camera's frame and
        whether it faces the camera (> 0), for all the poses in one call: numpy's stacked
        products are its 2-D ones slice by slice (the same BLAS call on the same strides)."""
        if not poses:
            return []
        cameras = np.array([camera for camera, _ in poses])
        targets = np.array([target for _, target in poses])
        corners = (_plate_local(self.plate_size_m) @ targets[:, :3, :3].transpose(0, 2, 1)
                   + targets[:, None, :3, 3])
        in_camera = ((corners - cameras[:, None, :3, 3]) @ cameras[:, :3, :3]).tolist()
        facing = ((cameras[:, None, :3, 3] - targets[:, None, :3, 3])
                  @ targets[:, :3, 2:3]).ravel().tolist()
        return list(zip(in_camera, facing, strict=True))

    def _warp_into(self, total: Image, in_camera: list[list[float]], facing: float,
                   k: Intrinsics, *, blank: bool) -> Box | None:
        """Add the plate whose corners are at `in_camera` (the camera's frame; `facing` > 0
        if it faces the camera) into `total`, or warp it straight in where `blank` (total
        zero there)."""
        if any(x <= 1e-3 for x, _, _ in in_camera) or facing <= 0:
            return None  # behind the camera, or seen from the back
        # project(corners, ...) from its first product, in plain floats (a sub-step's few
        # numbers cost numpy more in calls than in arithmetic).
        dst = project_camera_floats(in_camera, k)
        us, vs = [u for u, _ in dst], [v for _, v in dst]
        x0, y0 = max(math.floor(min(us)) - 1, 0), max(math.floor(min(vs)) - 1, 0)
        x1 = min(math.ceil(max(us)) + 2, k.width_px)
        y1 = min(math.ceil(max(vs)) + 2, k.height_px)
        if x1 <= x0 or y1 <= y0:
            return None  # outside the field of view
        level = self._level(dst)
        texture = self._pyramid[level]
        h = cv2.getPerspectiveTransform(
            self._edges[level], np.array([(u - x0, v - y0) for u, v in dst], np.float32))
        drawn = total[y0:y1, x0:x1]
        patch = drawn if blank else np.zeros((y1 - y0, x1 - x0), np.float32)
        cv2.warpPerspective(texture, h, (x1 - x0, y1 - y0), dst=patch,
                            flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_TRANSPARENT)
        if not blank:
            cv2.add(drawn, patch, dst=drawn)  # (numpy's += on a window: 3x the time)
        return x0, y0, x1, y1

    def _level(self, corners: list[tuple[float, float]]) -> int:
        """The coarsest pyramid level that still has a texel for every image pixel (so the
        bilinear warp minifies by less than 2, and never magnifies a coarse level)."""
        # (in plain floats: as numpy's norm sums the squares, for a quarter of its cost)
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

    def render_sum_into(self, total: Image, poses: Sequence[tuple[FloatArray, FloatArray]],
                        k: Intrinsics) -> Box | None:
        drawn: Box | None = None
        for camera_pose, target_pose in poses:
            drawn = _union(drawn, self.render_into(total, camera_pose, target_pose, k,
                                                   background=False))
        return drawn


class SensorNoise:
    """Gaussian read noise, drawn from a seeded bank: a few frames of unit normal noise,
    larger than the image, of which each field takes a window at a random frame and offset.
    Drawing 300,000 normals per field would cost 3 ms, a fifth of the field period.

    Most of a field is the uniform backdrop plus noise, the same for every field drawn from
    the same window: the bank is also kept quantized over the backdrop's level, so that a
    field starts as a copy of its window's bytes and only the plate's part is computed."""

    FRAMES = 8
    PAD_PX = 64

    def __init__(self, rng: np.random.Generator, height_px: int, width_px: int) -> None:
        self.rng = rng
        self.shape = (height_px, width_px)
        self._bank = rng.standard_normal(
            (self.FRAMES, height_px + self.PAD_PX, width_px + self.PAD_PX), dtype=np.float32)
        # The bank times the noise level (the same float32 products as scaling each window),
        # and that over a backdrop level quantized (mono8), made once per noise and level.
        self._scaled: tuple[tuple[float, float], Image, Mono8] | None = None

    def draw(self, noise_dn: float, background_level: float) -> tuple[Mono8, Image]:
        """A field's noise window, at a random frame and offset: the uniform backdrop plus
        that noise as mono8 (the field's own copy, `quantize`d), and the noise itself."""
        frame = int(self.rng.integers(self.FRAMES))
        dy, dx = (int(v) for v in self.rng.integers(self.PAD_PX + 1, size=2))
        h, w = self.shape
        key = (noise_dn, background_level)
        if self._scaled is None or self._scaled[0] != key:
            scaled = np.multiply(self._bank, noise_dn, dtype=np.float32)
            quantized = np.stack([
                quantize(np.zeros(frame_noise.shape, np.float32), 1, background_level,
                         frame_noise) for frame_noise in scaled])
            self._scaled = (key, scaled, quantized)
        _, scaled, quantized = self._scaled
        return (quantized[frame, dy:dy + h, dx:dx + w].copy(),
                scaled[frame, dy:dy + h, dx:dx + w])


def quantize(total: Image, renders: int, background_level: float, noise: Image | None,
             out: Mono8 | None = None) -> Mono8:
    """A field's grey levels from the sum of its `renders` sub-steps' differences from the
    backdrop (`total`, overwritten): their mean, plus the backdrop and the noise, rounded to
    the nearest (ties to even) and saturated to 0-255.

    In OpenCV's float32 arithmetic (IEEE's, as numpy's: the same numbers, at a third of
    numpy's time on a window of the field); the last sum rounds and saturates to mono8 in
    the same pass, as convertScaleAbs of the sum clipped at 0 did. Into `out` if given
    (a part of the field)."""
    if total.size > 1:
        if renders != 1:
            cv2.divide(total, renders, dst=total)  # type: ignore[call-overload]  # (a number)
        cv2.add(total, background_level, dst=total)
    else:  # (OpenCV's binding takes a 1 x 1 array with a scalar for two scalars)
        total /= renders
        total += background_level
    if noise is None:
        noise = np.zeros_like(total)
    if out is None:
        return np.asarray(cv2.add(total, noise, dtype=cv2.CV_8U), dtype=np.uint8)
    cv2.add(total, noise, dst=out, dtype=cv2.CV_8U)
    return out


# The sub-steps of an exposure are rendered at least this close together in the image (in
# pixels the target moves): finer steps would not change the blur.
BLUR_STEP_PX = 1.0


def blur_samples(samples: Sequence[tuple[FloatArray, FloatArray]], k: Intrinsics,
                 step_px: float = BLUR_STEP_PX) -> list[int]:
    """The indices of the sub-steps worth rendering: evenly spaced ones, one per `step_px`
    the target moves in the image over the exposure (all of them at most); a still target is
    rendered once."""
    return list(_picks(samples, k, step_px))


def _picks(samples: Sequence[tuple[FloatArray, FloatArray]], k: Intrinsics, step_px: float
           ) -> tuple[int, ...]:
    [(first_u, first_v)] = _centres_px(samples[0][1], samples[0][0], k)
    [(last_u, last_v)] = _centres_px(samples[-1][1], samples[-1][0], k)
    # (np.linalg.norm's own sum: the dot product, then its square root)
    moved = np.array([last_u - first_u, last_v - first_v])
    moved_px = math.sqrt(float(moved.dot(moved)))
    count = min(len(samples), max(1, math.ceil(moved_px / step_px) + 1))
    return _evenly_spaced(len(samples), count)


@functools.lru_cache(maxsize=256)
def _evenly_spaced(samples: int, count: int) -> tuple[int, ...]:
    """`count` indices of `samples` evenly spaced from the first to the last (an exposure's
    few sample counts and sub-step counts recur field after field)."""
    if count == samples:
        return tuple(range(samples))
    return tuple(int(i) for i in np.rint(np.linspace(0, samples - 1, count)))


@functools.lru_cache(maxsize=256)
def _averaged(picks: tuple[int, ...]) -> tuple[SubStep, ...]:
    """The plan that averages these sub-steps as they are (made once for each)."""
    return tuple(SubStep(i, 1.0 / len(picks)) for i in picks)


def _centres_px(target_pose: FloatArray, camera_pose: FloatArray, k: Intrinsics
                ) -> list[tuple[float, float]]:
    """Where the pinhole model puts the plate's centre, as floats: `project`'s first product,
    then project_camera_floats (the same numbers to the bit)."""
    offset = target_pose[None, :3, 3] - camera_pose[:3, 3]
    return project_camera_floats((offset @ camera_pose[:3, :3]).tolist(), k)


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
    picks = _picks(samples, k, max(step_px, BLUR_STEP_PX))
    if step_px <= BLUR_STEP_PX or len(picks) == len(samples):
        return list(_averaged(picks))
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


class _Scratch(threading.local):
    """Full-field float images that `expose` sums into, kept zero between fields (zeroed
    only where a field drew), one set per thread (a world renders on one thread, tests and
    benchmarks on others)."""

    def __init__(self) -> None:
        self.images: dict[tuple[str, int, int], Image] = {}

    def zeros(self, name: str, height_px: int, width_px: int) -> Image:
        image = self.images.get((name, height_px, width_px))
        if image is None:
            image = self.images[(name, height_px, width_px)] = np.zeros(
                (height_px, width_px), np.float32)
        return image


_SCRATCH = _Scratch()


def _union(a: Box | None, b: Box | None) -> Box | None:
    if a is None or b is None:
        return a if b is None else b
    return min(a[0], b[0]), min(a[1], b[1]), max(a[2], b[2]), max(a[3], b[3])


def expose(renderer: Renderer, samples: Sequence[tuple[FloatArray, FloatArray]],
           k: Intrinsics, *, noise_dn: float, noise: SensorNoise | None) -> Mono8:
    """One field: the mean of the sub-step renders over the exposure (as many as the motion
    and the renderer's blur_step_px need, see exposure_plan), plus Gaussian sensor noise of
    `noise_dn` grey levels (seeded, so a seed gives the same frames)."""
    if not samples:
        raise ValueError("an exposure needs at least one sub-step")
    plan = exposure_plan(samples, k, renderer.blur_step_px)
    try:
        return _expose(renderer, samples, k, plan, noise_dn, noise)
    except BaseException:
        _SCRATCH.images.clear()  # (a render that failed may have left some of them drawn)
        raise


def _expose(renderer: Renderer, samples: Sequence[tuple[FloatArray, FloatArray]],
            k: Intrinsics, plan: list[SubStep], noise_dn: float, noise: SensorNoise | None
            ) -> Mono8:
    total, drawn = _draw(renderer, samples, k, plan)
    # Outside what the sub-steps drew, the total is zero: there the field is the backdrop
    # plus the noise, quantized, which the noise bank keeps ready (SensorNoise.draw: the
    # same float32 operations); the rest is computed only where something was drawn.
    if noise_dn > 0 and noise is not None:
        field, noise_window = noise.draw(noise_dn, renderer.background_level)
    else:
        backdrop = quantize(np.zeros((1, 1), np.float32), len(plan),
                            renderer.background_level, None)
        field = np.full((k.height_px, k.width_px), backdrop[0, 0], np.uint8)
        noise_window = None
    if drawn is not None:
        x0, y0 = max(drawn[0], 0), max(drawn[1], 0)
        x1, y1 = min(drawn[2], k.width_px), min(drawn[3], k.height_px)
        if x1 > x0 and y1 > y0:
            part = total[y0:y1, x0:x1]
            quantize(part, len(plan), renderer.background_level,
                     None if noise_window is None else noise_window[y0:y1, x0:x1],
                     out=field[y0:y1, x0:x1])
            part.fill(0.0)
    return field


def _draw(renderer: Renderer, samples: Sequence[tuple[FloatArray, FloatArray]],
          k: Intrinsics, plan: list[SubStep]) -> tuple[Image, Box | None]:
    """The sum of the plan's sub-steps' differences from the backdrop (a full-field scratch
    image, zero outside the box returned; None: zero everywhere)."""
    total = _SCRATCH.zeros("total", k.height_px, k.width_px)
    # The sub-steps add their difference from the uniform backdrop, which is added once.
    if all(step.sweep is None for step in plan):
        return total, renderer.render_sum_into(total, [samples[s.index] for s in plan], k)
    drawn: Box | None = None
    for step in plan:
        camera_pose, target_pose = samples[step.index]
        if step.sweep is None:
            drawn = _union(drawn, renderer.render_into(total, camera_pose, target_pose, k,
                                                       background=False))
            continue
        swept = _SCRATCH.zeros("swept", k.height_px, k.width_px)
        box = renderer.render_into(swept, camera_pose, target_pose, k, background=False)
        if box is None:
            continue
        # Swept only about what was drawn (zero elsewhere), by the kernel's reach: the same
        # as sweeping the whole field, at the plate's cost.
        x0, y0, x1, y1 = box
        reach_y, reach_x = step.sweep.shape
        x0, y0 = max(x0 - reach_x, 0), max(y0 - reach_y, 0)
        x1, y1 = min(x1 + reach_x, k.width_px), min(y1 + reach_y, k.height_px)
        region = swept[y0:y1, x0:x1]
        total[y0:y1, x0:x1] += cv2.filter2D(
            region, -1, step.sweep, anchor=step.anchor,
            borderType=cv2.BORDER_REPLICATE) * (step.weight * len(plan))
        region.fill(0.0)
        drawn = _union(drawn, (x0, y0, x1, y1))
    return total, drawn


def target_centre_px(target_pose: FloatArray, camera_pose: FloatArray, k: Intrinsics
                     ) -> FloatArray:
    """Where the pinhole model puts the plate's centre in the image."""
    return np.asarray(_centres_px(target_pose, camera_pose, k)[0])

