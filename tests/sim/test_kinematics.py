"""The arms: the shipped URDFs, their kinematics against the DH table, and the target arm
following arc points."""

import math

import cv2
import numpy as np
import pytest
from numpy.testing import assert_allclose

from sim.assets import make_texture
from sim.puma560 import flange_in_base, within_limits
from sim.scene import FixationScene, ReachError
from sim.urdf import ASSETS, camera_arm_urdf, target_arm_urdf
from sim.world import SimWorld


def test_shipped_assets_are_what_the_generator_writes() -> None:
    from sim.assets import (
        DEFAULT_NODAL_OFFSET_M,
        PAN_LIMIT_DEG,
        PLATE_OFFSET_M,
        TARGET_PLATE_M,
    )

    assert (ASSETS / "puma560_target.urdf").read_text() == target_arm_urdf(TARGET_PLATE_M,
                                                                            PLATE_OFFSET_M)
    assert (ASSETS / "puma560_camera.urdf").read_text() == camera_arm_urdf(
        DEFAULT_NODAL_OFFSET_M, PAN_LIMIT_DEG)
    shipped = cv2.imread(str(ASSETS / "target.png"), cv2.IMREAD_GRAYSCALE)
    assert shipped is not None and np.array_equal(shipped, make_texture())


@pytest.fixture(scope="module")
def scene() -> FixationScene:
    return FixationScene(head_in_physx=True)  # (the head's links, to check camera_pose by)


def test_sapien_kinematics_match_the_dh_table(scene: FixationScene) -> None:
    arm = scene._arms.target
    flange = arm.find_link_by_name("flange")
    base = np.linalg.inv(scene._target_base)
    for q in ([0.1, -0.3, 0.2, 0.4, -1.0, 0.5], [0.5, 0.2, -1.5, -0.3, 0.8, 2.0]):
        arm.set_qpos(np.array(q))
        in_base = base @ flange.entity_pose.to_transformation_matrix()
        assert_allclose(in_base, flange_in_base(q), atol=1e-5)
    scene.place_target(scene.target_q)


def test_target_plate_follows_arc_points_within_1mm() -> None:
    world = SimWorld()
    for arc_deg, radius_m in [(0.0, 1.34), (5.0, 1.34), (-10.0, 1.37), (10.0, 1.37),
                              (-2.5, 1.34)]:
        world.set_target_arc(arc_deg, radius_m)
        for _ in range(565):  # one second to settle
            world.step(render_inline=False)
        goal = world.scene.arc_pose(arc_deg, radius_m)[:3, 3]
        plate = world.scene.target_pose()
        assert np.linalg.norm(plate[:3, 3] - goal) < 1e-3, (arc_deg, radius_m)
        true_deg, true_radius, _ = world.truth()
        assert true_deg == pytest.approx(arc_deg, abs=math.degrees(1e-3 / radius_m))
        assert true_radius == pytest.approx(radius_m, abs=1e-3)
        # The plate faces the pan axis.
        toward_axis = world.scene.pan_axis_m - plate[:3, 3]
        toward_axis[2] = 0
        cosine = plate[:3, 2] @ toward_axis / np.linalg.norm(toward_axis)
        assert cosine > math.cos(math.radians(0.5))


def test_solutions_respect_joint_limits(scene: FixationScene) -> None:
    for arc_deg in np.arange(-20, 21, 5.0):
        assert within_limits(scene.solve_arc(float(arc_deg), 1.37))


@pytest.mark.parametrize("arc_deg, radius_m", [(60.0, 1.34), (0.0, 0.5), (0.0, 3.0)])
def test_unreachable_arc_points_are_errors(scene: FixationScene, arc_deg: float,
                                           radius_m: float) -> None:
    with pytest.raises(ReachError, match="arc point"):
        scene.solve_arc(arc_deg, radius_m)


def test_camera_pose_follows_the_pan_joint_in_physx(scene: FixationScene) -> None:
    # The camera pose comes from the pan angle directly; it must be where PhysX's head puts it.
    for pan_deg in (0.0, 12.5, -33.0):
        scene.set_pan(pan_deg)
        scene.sync_head()
        link = scene._arms.pan_link.entity_pose.to_transformation_matrix()
        pose = scene.camera_pose()
        assert_allclose(pose[:3, :3], link[:3, :3], atol=1e-6)
        assert_allclose(pose[:3, 3], link[:3, 3] + link[:3, 0] * scene.layout.nodal_offset_m
                        + [0, 0, scene.camera_height_m - link[2, 3]], atol=1e-6)
    scene.set_pan(0.0)
    scene.sync_head()
