"""Camera fields: geometry against the pinhole model, motion blur, seeded noise, and the two
renderers against each other where SAPIEN can render."""

import math

import cv2
import numpy as np
import pytest

from protocol.config import WorldConfig
from protocol.messages import Optics
from sim.camera import Intrinsics, intrinsics, project
from sim.render import (
    BACKGROUND_LEVEL,
    ProjectionRenderer,
    expose,
    exposure_plan,
    load_texture,
    plate_corners,
    render,
    target_centre_px,
    vulkan_device_available,
)
from sim.render_cost import exposure_samples
from sim.renderers import sim_world, virtual_sapien
from sim.world import SimWorld

OPTICS = Optics()


@pytest.fixture(scope="module")
def world() -> SimWorld:
    return SimWorld()


def centroid_px(image: np.ndarray) -> np.ndarray:
    weight = np.abs(image.astype(np.float64) - BACKGROUND_LEVEL)
    rows, cols = np.indices(image.shape)
    return np.array([(weight * cols).sum(), (weight * rows).sum()]) / float(weight.sum())


@pytest.mark.parametrize("focal_mm", [19.9, 24.5, 60.6, 100.8])
@pytest.mark.parametrize("pan_deg", [0.0, 0.4, -0.7])
def test_plate_centre_lands_where_the_pinhole_puts_it(world: SimWorld, focal_mm: float,
                                                      pan_deg: float) -> None:
    # A uniform white plate: its image's centroid is its centre (to far below a pixel here).
    plain = ProjectionRenderer(np.full((64, 64), 255, np.uint8), world.scene.layout.plate_size_m)
    world.scene.set_pan(pan_deg)
    k = intrinsics(OPTICS, focal_mm)
    camera, target = world.scene.camera_pose(), world.scene.target_pose()
    image = render(plain, camera, target, k)
    predicted = target_centre_px(target, camera, k)
    assert np.linalg.norm(centroid_px(image) - predicted) < 0.5
    # And the pixel offset converts to the true visual angle (seen from the nodal point).
    offset = target[:3, 3] - camera[:3, 3]
    true_deg = math.degrees(math.atan2(offset @ camera[:3, 1], offset @ camera[:3, 0]))
    # (SAPIEN keeps poses in float32: agreement to 1e-6 deg, a thousandth of a pixel)
    assert k.horizontal_angle_deg(predicted[0]) == pytest.approx(true_deg, abs=1e-6)
    world.scene.set_pan(0.0)


def test_nodal_offset_gives_the_papers_k_v(world: SimWorld) -> None:
    # K_V = visual angle / (target angle - pan angle) for small errors, at 1.34 m: 0.9.
    k = intrinsics(OPTICS, 24.5)
    world.scene.set_pan(-0.5)
    u = target_centre_px(world.scene.target_pose(), world.scene.camera_pose(), k)[0]
    target_deg = world.truth()[0]
    assert k.horizontal_angle_deg(u) / (target_deg + 0.5) == pytest.approx(0.9, abs=0.002)
    world.scene.set_pan(0.0)


def test_a_moving_target_blurs_along_its_motion(world: SimWorld) -> None:
    # Pan the camera at 30 deg/s through one exposure (the same relative motion as a target
    # moving at 30 deg/s): the plate smears horizontally by K_V * 30 deg/s * 16.7 ms.
    k = intrinsics(OPTICS, 24.5)
    target = world.scene.target_pose()
    steps = 10
    samples = []
    for i in range(steps):
        world.scene.set_pan(-30.0 * 0.0167 * (i / (steps - 1) - 0.5))
        samples.append((world.scene.camera_pose(), target))
    world.scene.set_pan(0.0)
    still = expose(world.renderer, samples[steps // 2: steps // 2 + 1], k, noise_dn=0, noise=None)
    moving = expose(world.renderer, samples, k, noise_dn=0, noise=None)

    def extent_px(image: np.ndarray) -> int:
        columns = np.abs(image.astype(float) - BACKGROUND_LEVEL).max(axis=0) > 2
        return int(columns.sum())

    smear_px = 0.9 * math.radians(30.0 * 0.0167) * k.fx_px  # ~19 px
    assert extent_px(moving) - extent_px(still) == pytest.approx(smear_px, abs=4)
    # Edges are softer: less horizontal gradient energy.
    def sharpness(image: np.ndarray) -> float:
        return float(np.abs(np.diff(image.astype(float), axis=1)).sum())

    assert sharpness(moving) < 0.5 * sharpness(still)


def test_same_seed_same_frames() -> None:
    def frames(seed: int) -> list[bytes]:
        from protocol.config import WorldConfig

        w = SimWorld(WorldConfig(seed=seed))
        out: list[bytes] = []
        while len(out) < 3:
            w.step()
            field = w.grab_field()
            if field is not None:
                out.append(field.image.tobytes())
        return out

    assert frames(7) == frames(7)
    assert frames(7) != frames(8)


needs_sapien = pytest.mark.skipif(
    not vulkan_device_available(),
    reason="SAPIEN's renderer needs a Vulkan device, and none is here (Mesa >= 25's lavapipe "
           "gives one on a CPU: scripts/setup installs it on Debian 12 and 13; Debian 12's own "
           "Mesa 22.3 lacks descriptorBindingPartiallyBound)")
# SAPIEN's first render compiles its shaders: 20-100 s on lavapipe on a loaded 2-core machine.
sapien_time = pytest.mark.timeout(900)
FOCAL_LENGTHS_MM = (19.9, 24.5, 39.8, 60.6, 80.5, 100.8)
# Long focal lengths render a larger plate (23 s a case on lavapipe): the default suite keeps
# the ends of the range, the rest run with -m slow.
SLOW_ON_CPU = pytest.mark.slow
PAN_RATE_DPS = 30.0


@pytest.fixture(scope="module")
def sapien_world() -> SimWorld:
    import sapien

    from sim.render import SapienRenderer

    return SimWorld(render_system=sapien.render.RenderSystem(),
                    renderer_factory=lambda scene: SapienRenderer(
                        scene, OPTICS.width_px, OPTICS.height_px))


def plate_window(world: SimWorld, camera: np.ndarray, target: np.ndarray,
                 k: Intrinsics, pad_px: int = 0) -> tuple[slice, slice]:
    """The pixels the plate covers (its projected corners' bounding box, `pad_px` wider each
    way): SAPIEN draws the arm and flange around it, which the projection renderer leaves
    out."""
    corners = project(plate_corners(target, world.scene.layout.plate_size_m), camera, k)
    (x0, y0), (x1, y1) = np.floor(corners.min(axis=0)), np.ceil(corners.max(axis=0)) + 1
    return (slice(max(0, int(y0) - pad_px), int(y1) + pad_px),
            slice(max(0, int(x0) - pad_px), int(x1) + pad_px))


def ncc(a: np.ndarray, b: np.ndarray) -> float:
    za, zb = (a - a.mean()) / a.std(), (b - b.mean()) / b.std()
    return float((za * zb).mean())


def plate_interior(world: SimWorld, camera: np.ndarray, target: np.ndarray, k: Intrinsics,
                   inset_px: float = 1.5) -> np.ndarray:
    """A mask of the pixels inside the plate's projected outline, `inset_px` in from it:
    only the texture, never the flange and arm SAPIEN draws around and behind the plate."""
    corners = project(plate_corners(target, world.scene.layout.plate_size_m), camera, k)
    out = corners - corners.mean(axis=0)
    inset = corners - out * (inset_px / np.linalg.norm(out, axis=1, keepdims=True))
    mask = np.zeros((k.height_px, k.width_px), np.uint8)
    cv2.fillConvexPoly(mask, np.round(inset * 16).astype(np.int32), 1, shift=4)
    return mask.astype(bool)


def texture_centroid_px(image: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """Where the texture's darkness is, inside the mask (the same mask for both renderers:
    a shift of the texture moves it)."""
    weight = np.where(mask, 255.0 - image.astype(np.float64), 0.0)
    rows, cols = np.indices(image.shape)
    return np.array([(weight * cols).sum(), (weight * rows).sum()]) / float(weight.sum())


def blur_length_px(still: np.ndarray, moving: np.ndarray, expected_px: float) -> float:
    """The exposure blur: the length of the horizontal box (and its offset) that best turns
    the still field into the moving one (least squares, 0.5 px steps from half to twice
    `expected_px`). The head's pan moves the whole picture, arm and plate alike, so one box
    explains it."""
    still, moving = still.astype(np.float32), moving.astype(np.float32)
    best = (math.inf, 0.0)
    for length in np.arange(round(expected_px / 2), 2 * expected_px, 0.5):
        for offset in np.arange(-2.0, 2.01, 0.25):
            reach = math.ceil(length / 2 + abs(offset)) + 2
            xs = np.linspace(offset - length / 2, offset + length / 2, int(length * 8) + 2)
            left = np.floor(xs).astype(int) + reach
            kernel = np.zeros(2 * reach + 2, np.float64)
            np.add.at(kernel, left, 1 - (xs - np.floor(xs)))
            np.add.at(kernel, left + 1, xs - np.floor(xs))
            kernel = (kernel[:-1] / kernel.sum()).astype(np.float32)
            boxed = cv2.filter2D(still, -1, kernel[::-1].reshape(1, -1).copy(),
                                 anchor=(reach, 0), borderType=cv2.BORDER_REPLICATE)
            error = float(((boxed - moving) ** 2)[:, 8:-8].mean())
            best = min(best, (error, float(length)))
    return best[1]


def blur_rows(world: SimWorld, camera: np.ndarray, target: np.ndarray, k: Intrinsics,
              room_px: int) -> tuple[slice, slice]:
    """The plate's rows (3 px in from its edges) and its columns with `room_px` each side."""
    corners = project(plate_corners(target, world.scene.layout.plate_size_m), camera, k)
    y0, y1 = int(corners[:, 1].min()) + 3, int(corners[:, 1].max()) - 3
    x0, x1 = int(corners[:, 0].min()) - room_px, int(corners[:, 0].max()) + room_px
    return slice(y0, y1), slice(max(0, x0), min(k.width_px, x1))


@needs_sapien
@sapien_time
@pytest.mark.parametrize("focal_mm", [
    f if f in (19.9, 100.8) else pytest.param(f, marks=SLOW_ON_CPU) for f in FOCAL_LENGTHS_MM])
def test_sapien_and_projection_renderers_agree(sapien_world: SimWorld, focal_mm: float) -> None:
    # The same scene and pose, the same texture: the target lands on the same pixels
    # (centroid of the texture inside the plate's outline within 0.5 px), looks the same
    # (NCC of its window >= 0.9), and blurs the same when the head pans at 30 deg/s through
    # an exposure (blur length within 10 %). (Before: SAPIEN drew the URDF's plain plate over
    # the texture, its principal point half a pixel off, and the whole-image centroid took
    # in the arm: 2.97 px; then the projection renderer drew coarse pyramid levels up to
    # 0.4 px right of and below SAPIEN's mipmaps.)
    projection = ProjectionRenderer(load_texture(), sapien_world.scene.layout.plate_size_m)
    k = intrinsics(OPTICS, focal_mm)
    scene = sapien_world.scene
    for pan_deg in (0.0, 0.5):
        scene.set_pan(pan_deg)
        camera, target = scene.camera_pose(), scene.target_pose()
        window = plate_window(sapien_world, camera, target, k)
        ours = render(projection, camera, target, k)
        theirs = render(sapien_world.renderer, camera, target, k)
        inside = plate_interior(sapien_world, camera, target, k)
        assert np.linalg.norm(texture_centroid_px(ours, inside)
                              - texture_centroid_px(theirs, inside)) <= 0.5
        assert ncc(ours[window], theirs[window]) >= 0.9
    scene.set_pan(0.0)
    samples = exposure_samples(scene, sapien_world.settings.exposure_s, PAN_RATE_DPS)
    middle = samples[len(samples) // 2: len(samples) // 2 + 1]
    expected_px = 0.9 * math.radians(PAN_RATE_DPS * sapien_world.settings.exposure_s) * k.fx_px
    # Wide enough for the blur (K_V x 30 deg/s x 16.7 ms: 16 px at 19.9 mm, 79 at 100.8 mm).
    rows = blur_rows(sapien_world, *middle[0], k, room_px=round(expected_px) + 8)
    blurs = [blur_length_px(expose(renderer, middle, k, noise_dn=0, noise=None)[rows],
                            expose(renderer, samples, k, noise_dn=0, noise=None)[rows],
                            expected_px)
             for renderer in (projection, sapien_world.renderer)]
    assert blurs[0] == pytest.approx(expected_px, rel=0.1)
    assert blurs[1] == pytest.approx(blurs[0], rel=0.1)


@needs_sapien
@sapien_time
@pytest.mark.parametrize("focal_mm", (24.5, pytest.param(100.8, marks=SLOW_ON_CPU)))
def test_virtual_sapien_settings_keep_the_blur(sapien_world: SimWorld, focal_mm: float) -> None:
    # The virtual runner's SAPIEN (minimal shader, sub-steps 8 px apart swept between, a
    # window about the plate) against the reference (default shader, every sub-step, the
    # whole field): the same field where the target is, at 30 deg/s.
    virtual = sim_world(WorldConfig(), OPTICS, "sapien", virtual_sapien(2.0))
    k = intrinsics(OPTICS, focal_mm)
    samples = exposure_samples(sapien_world.scene, sapien_world.settings.exposure_s,
                               PAN_RATE_DPS)
    middle = samples[len(samples) // 2: len(samples) // 2 + 1]
    expected_px = 0.9 * math.radians(PAN_RATE_DPS * sapien_world.settings.exposure_s) * k.fx_px
    rows = blur_rows(sapien_world, *middle[0], k, room_px=round(expected_px) + 8)
    reference = [expose(sapien_world.renderer, s, k, noise_dn=0, noise=None)[rows]
                 for s in (middle, samples)]
    ours = [expose(virtual.renderer, s, k, noise_dn=0, noise=None)[rows]
            for s in (middle, samples)]
    renders = len(exposure_plan(samples, k, virtual.renderer.blur_step_px))
    assert renders == min(len(samples), math.ceil(expected_px / 8.0) + 1)
    assert ncc(ours[0].astype(float), reference[0].astype(float)) >= 0.99  # the shaders
    assert ncc(ours[1].astype(float), reference[1].astype(float)) >= 0.99
    assert blur_length_px(ours[0], ours[1], expected_px) == pytest.approx(
        blur_length_px(reference[0], reference[1], expected_px), rel=0.1)


@needs_sapien
@sapien_time
def test_sapien_render_shows_the_target_texture(sapien_world: SimWorld) -> None:
    k = intrinsics(OPTICS, 24.5)
    camera, target = sapien_world.scene.camera_pose(), sapien_world.scene.target_pose()
    window = plate_window(sapien_world, camera, target, k)
    inside = (slice(window[0].start + 2, window[0].stop - 2),
              slice(window[1].start + 2, window[1].stop - 2))
    theirs = render(sapien_world.renderer, camera, target, k)[inside]
    plain = render(ProjectionRenderer(np.full((64, 64), 230, np.uint8),
                                      sapien_world.scene.layout.plate_size_m),
                   camera, target, k)[inside]
    texture = load_texture().astype(np.float64)
    # A plain plate is flat inside its edges; the textured one spreads its grey levels as
    # the texture does (std 56 of 0-255), about the texture's mean grey.
    assert plain.std() < 1.0
    assert theirs.std() > 0.8 * texture.std()
    assert theirs.mean() == pytest.approx(texture.mean(), abs=10.0)
