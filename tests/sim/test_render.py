"""Camera fields: geometry against the pinhole model, motion blur, seeded noise, and the two
renderers against each other where SAPIEN can render."""

import math

import numpy as np
import pytest

from protocol.messages import Optics
from sim.camera import intrinsics
from sim.render import (
    BACKGROUND_LEVEL,
    ProjectionRenderer,
    expose,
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


@pytest.mark.skipif(not vulkan_device_available(),
                    reason="SAPIEN's renderer needs a Vulkan device, and none is here "
                           "(Debian 12's lavapipe lacks VK_KHR_external_semaphore_fd)")
def test_sapien_and_projection_renderers_agree_within_a_pixel() -> None:
    import sapien

    from sim.render import SapienRenderer

    world = SimWorld(render_system=sapien.render.RenderSystem(),
                     renderer_factory=lambda scene: SapienRenderer(
                         scene, OPTICS.width_px, OPTICS.height_px))
    projection = ProjectionRenderer(np.full((64, 64), 255, np.uint8),
                                    world.scene.layout.plate_size_m)
    k = intrinsics(OPTICS, 24.5)
    for pan_deg in (0.0, 0.5):
        world.scene.set_pan(pan_deg)
        camera, target = world.scene.camera_pose(), world.scene.target_pose()
        ours = centroid_px(render(projection, camera, target, k))
        theirs = centroid_px(render(world.renderer, camera, target, k))
        assert np.linalg.norm(ours - theirs) < 1.0
