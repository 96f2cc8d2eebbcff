"""The tracker pads only the part of the field it searches, and only where that part goes
past the field's edge: the same detections to the bit as padding a copy of the whole field
(the reference here), for targets inside, near the borders, out of the field, and lost."""

import math

import cv2
import numpy as np
import numpy.typing as npt
import pytest

from protocol.config import WorldConfig
from protocol.messages import Optics
from services.vision.core import PaddedField, TargetTracker
from sim.assets import TARGET_PLATE_M
from sim.camera import intrinsics
from sim.render import expose, load_texture
from sim.world import SimWorld

OPTICS = Optics()
Mono8 = npt.NDArray[np.uint8]


class CopiedPadding(PaddedField):
    """The field padded as a whole, with its border rows' median (np.median's)."""

    def __init__(self, image: Mono8, pad: int) -> None:
        super().__init__(image, pad)
        background = int(np.median(np.concatenate([image[0], image[-1]])))
        self.padded = cv2.copyMakeBorder(image, pad, pad, pad, pad, cv2.BORDER_CONSTANT,
                                         value=background)
        assert self.padded.shape == self.shape

    def region(self, y0: int, y1: int, x0: int, x1: int) -> Mono8:
        return np.asarray(self.padded[y0:y1, x0:x1])


class ReferenceTracker(TargetTracker):
    """The tracker as it was first written: the whole field padded, then searched."""

    def _padded(self, image: Mono8, pad: int) -> PaddedField:
        return CopiedPadding(image, pad)


def trackers() -> tuple[TargetTracker, TargetTracker]:
    settings = dict(target_distance_m=1.489, score_threshold=0.5, search_margin_deg=2.0)
    return (TargetTracker(load_texture(), TARGET_PLATE_M, OPTICS, **settings),
            ReferenceTracker(load_texture(), TARGET_PLATE_M, OPTICS, **settings))


@pytest.fixture(scope="module")
def world() -> SimWorld:
    return SimWorld(WorldConfig(noise_dn=2.0, seed=4))


def test_padded_field_regions_are_the_padded_copys() -> None:
    rng = np.random.default_rng(1)
    for width in range(1, 40):  # (its background: the border rows' median, as np.median's)
        image = rng.integers(0, 256, (3, width), dtype=np.uint8)
        assert PaddedField(image, 2).background() == CopiedPadding(image, 2).padded[0, 0]
    image = rng.integers(0, 256, (48, 64), dtype=np.uint8)
    for pad in (0, 1, 7, 40, 90):
        ours, theirs = PaddedField(image, pad), CopiedPadding(image, pad)
        assert ours.shape == theirs.shape
        height, width = theirs.shape
        for _ in range(200):
            y0, y1 = sorted(int(v) for v in rng.integers(0, height + 1, size=2))
            x0, x1 = sorted(int(v) for v in rng.integers(0, width + 1, size=2))
            assert np.array_equal(ours.region(y0, y1, x0, x1), theirs.region(y0, y1, x0, x1))


@pytest.mark.parametrize("focal_mm", [12.5, 24.5, 60.6, 100.8])
def test_detections_are_the_padded_copys(world: SimWorld, focal_mm: float) -> None:
    rng = np.random.default_rng(round(focal_mm * 10))
    k = intrinsics(OPTICS, focal_mm)
    half_fov_deg = math.degrees(math.atan(k.width_px / 2 / k.fx_px))
    ours, theirs = trackers()
    kinds = {"tracked": 0, "near an edge": 0, "lost": 0}
    # The target (where in the field, in half-widths from its centre) slides to each edge and
    # past it, jumps back in, and the tracker is told now and then to search elsewhere.
    path = [0.0, 0.1, 0.3, 0.5, 0.7, 0.85, 0.92, 0.97, 1.0, 1.03, 1.1, 1.3, 0.4, 0.2, -0.2,
            -0.5, -0.8, -0.9, -0.96, -1.0, -1.04, -1.2, -0.3, 0.0, 0.6, 0.95, -0.95, 0.0]
    for step, where in enumerate(path):
        pan_deg = where * half_fov_deg / 0.9 + float(rng.normal(0.0, 0.01)) * half_fov_deg
        world.scene.set_pan(pan_deg)
        image = expose(world.renderer, [(world.scene.camera_pose(), world.scene.target_pose())],
                       k, noise_dn=2.0, noise=world.noise)
        if step % 9 == 4:
            ours.last = theirs.last = (float(rng.uniform(-20, k.width_px + 20)),
                                       float(rng.uniform(-20, k.height_px + 20)))
        found = ours.find(image, focal_mm)
        assert found == theirs.find(image, focal_mm)
        assert ours.last == theirs.last
        edge = min(found.u_px, k.width_px - found.u_px)
        kinds["lost" if found.lost else "near an edge" if edge < 40 else "tracked"] += 1
    world.scene.set_pan(0.0)
    assert min(kinds.values()) >= 3, kinds
