"""Camera fields: geometry against the pinhole model, motion blur, seeded noise, and the two
renderers against each other where SAPIEN can render."""

import math

import numpy as np
import pytest

from protocol.messages import Optics
from sim.camera import Intrinsics, intrinsics, project
from sim.render import (
    BACKGROUND_LEVEL,
    ProjectionRenderer,
    expose,
    load_texture,
    plate_corners,
    render,
    target_centre_px,
    vulkan_device_available,
)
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
FOCAL_LENGTHS_MM = (19.9, 24.5, 39.8, 60.6, 80.5, 100.8)


@pytest.fixture(scope="module")
def sapien_world() -> SimWorld:
    import sapien

    from sim.render import SapienRenderer

    # (its first render takes 20-70 s on lavapipe here: the shaders are compiled)
    return SimWorld(render_system=sapien.render.RenderSystem(),
                    renderer_factory=lambda scene: SapienRenderer(
                        scene, OPTICS.width_px, OPTICS.height_px))


def plate_window(world: SimWorld, camera: np.ndarray, target: np.ndarray,
                 k: Intrinsics) -> tuple[slice, slice]:
    """The pixels the plate covers (its projected corners' bounding box): SAPIEN draws the
    arm and flange around it, which the projection renderer leaves out."""
    corners = project(plate_corners(target, world.scene.layout.plate_size_m), camera, k)
    (x0, y0), (x1, y1) = np.floor(corners.min(axis=0)), np.ceil(corners.max(axis=0)) + 1
    return slice(int(y0), int(y1)), slice(int(x0), int(x1))


def ncc(a: np.ndarray, b: np.ndarray) -> float:
    za, zb = (a - a.mean()) / a.std(), (b - b.mean()) / b.std()
    return float((za * zb).mean())


@needs_sapien
@pytest.mark.parametrize("focal_mm", FOCAL_LENGTHS_MM)
def test_sapien_and_projection_renderers_agree_within_a_pixel(sapien_world: SimWorld,
                                                              focal_mm: float) -> None:
    # The same scene and pose, the same texture: the target lands on the same pixels and
    # looks the same. (Before: SAPIEN drew the URDF's plain plate over the texture, its
    # principal point half a pixel off, and the whole-image centroid took in the arm: 2.97 px.)
    projection = ProjectionRenderer(load_texture(), sapien_world.scene.layout.plate_size_m)
    k = intrinsics(OPTICS, focal_mm)
    for pan_deg in (0.0, 0.5):
        sapien_world.scene.set_pan(pan_deg)
        camera, target = sapien_world.scene.camera_pose(), sapien_world.scene.target_pose()
        window = plate_window(sapien_world, camera, target, k)
        ours = render(projection, camera, target, k)[window]
        theirs = render(sapien_world.renderer, camera, target, k)[window]
        assert np.linalg.norm(centroid_px(ours) - centroid_px(theirs)) < 1.0
        assert ncc(ours, theirs) >= 0.9
    sapien_world.scene.set_pan(0.0)


@needs_sapien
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
