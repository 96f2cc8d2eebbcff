"""The NCC tracker on rendered fields: accuracy against the pinhole model, the search
window, losing and re-finding the target."""

import numpy as np
import pytest

from protocol.config import WorldConfig
from protocol.messages import Optics
from services.vision.core import TargetTracker
from sim.assets import TARGET_PLATE_M
from sim.camera import intrinsics
from sim.render import expose, load_texture, target_centre_px
from sim.world import SimWorld

OPTICS = Optics()


@pytest.fixture(scope="module")
def world() -> SimWorld:
    return SimWorld(WorldConfig(noise_dn=2.0, seed=3))


def tracker() -> TargetTracker:
    return TargetTracker(load_texture(), TARGET_PLATE_M, OPTICS, target_distance_m=1.489,
                         score_threshold=0.5, search_margin_deg=2.0)


def field_at(world: SimWorld, pan_deg: float, focal_mm: float) -> np.ndarray:
    world.scene.set_pan(pan_deg)
    k = intrinsics(OPTICS, focal_mm)
    image = expose(world.renderer, [(world.scene.camera_pose(), world.scene.target_pose())], k,
                   noise_dn=2.0, noise=world.noise)
    world.scene.set_pan(0.0)
    return image


@pytest.mark.parametrize("focal_mm", [19.9, 24.5, 39.8, 60.6, 80.5, 100.8])
@pytest.mark.parametrize("pan_deg", [0.0, 0.35, -0.6])
def test_finds_the_target_within_half_a_pixel(world: SimWorld, focal_mm: float,
                                              pan_deg: float) -> None:
    k = intrinsics(OPTICS, focal_mm)
    image = field_at(world, pan_deg, focal_mm)
    world.scene.set_pan(pan_deg)
    true_u = target_centre_px(world.scene.target_pose(), world.scene.camera_pose(), k)[0]
    world.scene.set_pan(0.0)
    found = tracker().find(image, focal_mm)  # whole-field search
    assert not found.lost and found.score > 0.9
    assert found.u_px == pytest.approx(true_u, abs=0.5)
    assert found.visual_error_deg == pytest.approx(k.horizontal_angle_deg(true_u), abs=0.5 * (
        np.degrees(1 / k.fx_px)))


def test_windowed_search_follows_and_agrees(world: SimWorld) -> None:
    t = tracker()
    whole = t.find(field_at(world, 0.0, 24.5), 24.5)
    assert t.last is not None  # the next search is windowed
    nearby = t.find(field_at(world, 0.2, 24.5), 24.5)
    fresh = tracker().find(field_at(world, 0.2, 24.5), 24.5)
    assert nearby.u_px == pytest.approx(fresh.u_px, abs=0.2)
    # Panning positively turns the camera left: the target moves right in the image, and the
    # visual error (the pan that would centre it) turns negative.
    assert nearby.u_px > whole.u_px and nearby.visual_error_deg < 0


def test_target_out_of_view_is_lost_then_found_again(world: SimWorld) -> None:
    t = tracker()
    assert not t.find(field_at(world, 0.0, 100.8), 100.8).lost
    gone = t.find(field_at(world, 3.0, 100.8), 100.8)  # FOV/2 is 1.8 deg at 100.8 mm
    assert gone.lost and gone.visual_error_deg == 0.0 and t.last is None
    back = t.find(field_at(world, 0.1, 100.8), 100.8)
    assert not back.lost


@pytest.mark.parametrize("focal_mm", [24.5, 100.8])
def test_a_target_half_out_of_the_field_is_still_found(world: SimWorld, focal_mm: float
                                                       ) -> None:
    k = intrinsics(OPTICS, focal_mm)
    half_fov_deg = float(np.degrees(np.arctan(k.cx_px / k.fx_px)))
    edge_pan_deg = (half_fov_deg - 0.1) / 0.9  # the image moves K_V = 0.9 deg per pan deg
    for pan_deg in (edge_pan_deg, -edge_pan_deg):  # near each edge
        image = field_at(world, pan_deg, focal_mm)
        world.scene.set_pan(pan_deg)
        true_u = target_centre_px(world.scene.target_pose(), world.scene.camera_pose(), k)[0]
        world.scene.set_pan(0.0)
        assert min(true_u, k.width_px - true_u) < 0.3 * TARGET_PLATE_M / 1.489 * k.fx_px
        found = tracker().find(image, focal_mm)
        assert not found.lost, (pan_deg, found.score)
        assert found.u_px == pytest.approx(true_u, abs=1.0)
    gone = field_at(world, edge_pan_deg + 1.0, focal_mm)  # its centre out of the field
    assert tracker().find(gone, focal_mm).lost


def test_a_blank_field_is_lost() -> None:
    blank = np.full((480, 640), 120, np.uint8)
    blank += np.random.default_rng(0).integers(0, 3, blank.shape, dtype=np.uint8)
    assert tracker().find(blank, 24.5).lost


@pytest.mark.parametrize("focal_mm", [19.9, 24.5, 39.8, 60.6, 80.5, 100.8])
def test_a_target_blurred_as_at_the_predictive_laws_boundary_is_found(
        world: SimWorld, focal_mm: float) -> None:
    """At the predictive law's 1 Hz boundary the error in the image swings up to FOV/2, so
    the target crosses the image at up to 2 pi f FOV/2 (47 deg/s at 24.5 mm): over one
    exposure it smears ~33 px at every focal length. The matcher still finds it, with room
    above the 0.5 threshold (0.65-0.83 measured), near the middle of its smear: the NCC's
    peak is flat along the smear, and where on it the texture puts the peak is up to 0.14
    of the blur off (measured), hence 0.2. The exposure's sub-steps are the world's physics
    steps, as in SimWorld."""
    k = intrinsics(OPTICS, focal_mm)
    config = WorldConfig()
    exposure_s = min(config.exposure_s, 1 / config.field_rate_hz)
    half_fov_deg = float(np.degrees(np.arctan(k.cx_px / k.fx_px)))
    pan_dps = 2 * np.pi * 1.0 * half_fov_deg / 0.9  # the image moves K_V = 0.9 deg per pan deg
    steps = round(exposure_s * 565.0) + 1
    samples = []
    for i in range(steps):
        world.scene.set_pan(pan_dps * exposure_s * (i / (steps - 1) - 0.5))
        samples.append((world.scene.camera_pose(), world.scene.target_pose()))
    world.scene.set_pan(0.0)
    image = expose(world.renderer, samples, k, noise_dn=2.0, noise=world.noise)
    first, last = (target_centre_px(t, c, k)[0] for c, t in (samples[0], samples[-1]))
    blur_px = abs(last - first)
    assert 30.0 < blur_px < 36.0
    found = tracker().find(image, focal_mm)
    assert not found.lost and found.score > 0.6, found.score
    assert found.u_px == pytest.approx((first + last) / 2, abs=0.2 * blur_px)
