"""The target arm's PhysX at a lower rate than the world's tick (world.arm_physics_ticks):
the plate's pose between PhysX steps, interpolated, against the arm stepped at every tick."""

import math

import numpy as np
import numpy.typing as npt
import pytest
import sapien

from protocol.config import MAX_ARM_PHYSICS_TICKS, WorldConfig
from services.target_robot.core import (
    CONTROL_RATE_HZ,
    ArmKinematics,
    MotionGenerator,
    MotionSpec,
)
from sim.scene import FixationScene, _between
from sim.world import SimWorld

FloatArray = npt.NDArray[np.float64]
DEFAULT_TICKS = WorldConfig().arm_physics_ticks
# The paper's fastest sinusoid (Table 1: 0.5 deg at 0.3 s) and fastest ramp (Table 2:
# 32 deg/s), on their radii, as the target robot sends them (250 Hz, from ruckig).
SINUSOID = MotionSpec(kind="sinusoid", radius_m=1.34, amplitude_deg=0.5, period_s=0.3,
                      cycles=6)
RAMP = MotionSpec(kind="ramps", radius_m=1.37, velocities_dps=(32.0,), arc_deg=20.0)


@pytest.fixture(scope="module")
def scene() -> FixationScene:
    return FixationScene()


def followed(scene: FixationScene, spec: MotionSpec, ticks: int
             ) -> tuple[FloatArray, FloatArray]:
    """The plate's pose (4x4) and true arc angle (deg) at every world tick along a motion
    streamed as the target robot streams it."""
    arm = ArmKinematics(lambda arc, q0: scene.solve_arc(arc, spec.radius_m, initial_q=q0),
                        spec.radius_m)
    points = list(MotionGenerator(spec, arm, dt_s=1 / CONTROL_RATE_HZ))
    world = SimWorld(WorldConfig(noise_dn=0.0, arm_physics_ticks=ticks, radius_m=spec.radius_m))
    poses, arcs, sent = [], [], 0
    end_s = len(points) / CONTROL_RATE_HZ + 0.3  # (and the drives' settling after it)
    while world.time_s < end_s:
        while sent < len(points) and sent / CONTROL_RATE_HZ <= world.time_s:
            point = points[sent]
            world.set_target_arc(point.arc_deg, spec.radius_m, point.velocity_dps)
            sent += 1
        world.step(render_inline=False)
        poses.append(np.array(world.scene.target_pose(), dtype=np.float64))
        arcs.append(world.truth()[0])
    return np.array(poses), np.array(arcs)


def rotation_deg(a: FloatArray, b: FloatArray) -> FloatArray:
    """The angle between the rotations of two stacks of poses (from the chord: arccos of
    the trace loses float32's last digits to ~0.03 deg)."""
    chord = np.linalg.norm(a[:, :3, :3] - b[:, :3, :3], axis=(1, 2)) / (2 * math.sqrt(2))
    angle_deg: FloatArray = np.degrees(2 * np.arcsin(np.minimum(chord, 1.0)))
    return angle_deg


@pytest.mark.parametrize("spec, position_mm, arc_deg", [
    (SINUSOID, 0.8, 0.035),  # measured at 4 ticks: 0.55 mm, 0.024 deg
    (RAMP, 1.8, 0.075),  # measured at 4 ticks: 1.2 mm, 0.051 deg (in the ramp's turns)
])
def test_the_plate_follows_the_565_hz_arm(scene: FixationScene, spec: MotionSpec,
                                         position_mm: float, arc_deg: float) -> None:
    full, full_arcs = followed(scene, spec, 1)
    poses, arcs = followed(scene, spec, DEFAULT_TICKS)
    assert len(poses) == len(full)
    moved_mm = np.linalg.norm(full[:, :3, 3] - full[0, :3, 3], axis=1).max() * 1e3
    assert moved_mm > 10.0  # (the motion moved the plate)
    error_mm = np.linalg.norm(poses[:, :3, 3] - full[:, :3, 3], axis=1) * 1e3
    assert error_mm.max() < position_mm
    assert rotation_deg(poses, full).max() < 2 * arc_deg
    assert np.abs(arcs - full_arcs).max() < arc_deg
    # Continuous: no jump where PhysX steps (the extrapolated pose's would be a h^2 / 2),
    # the largest move from one tick to the next as at 565 Hz.
    assert np.abs(np.diff(arcs)).max() < 1.1 * np.abs(np.diff(full_arcs)).max()


def test_the_arm_stays_stable_at_the_longest_step(scene: FixationScene) -> None:
    poses, arcs = followed(scene, RAMP, MAX_ARM_PHYSICS_TICKS)
    _, full_arcs = followed(scene, RAMP, 1)
    assert np.isfinite(poses).all()
    # measured at 8 ticks (14 ms steps): 0.11 deg, in the ramp's turns; at 20 ticks 1.5 deg
    assert np.abs(arcs - full_arcs).max() < 0.15
    assert abs(arcs[-1] - full_arcs[-1]) < 0.02  # settled where the 565 Hz arm settles


def test_the_same_seed_gives_the_same_world(scene: FixationScene) -> None:
    first, _ = followed(scene, SINUSOID, DEFAULT_TICKS)
    again, _ = followed(scene, SINUSOID, DEFAULT_TICKS)
    assert np.array_equal(first, again)


def test_physx_steps_every_kth_tick_by_k_ticks() -> None:
    world = SimWorld(WorldConfig(noise_dn=0.0, arm_physics_ticks=3))
    assert world.dt_s == pytest.approx(1 / 565)
    assert world.scene.physics_dt_s == pytest.approx(3 / 565)
    due = []
    for _ in range(9):
        due.append(world.scene.physics_due)
        world.step(render_inline=False)
    assert due == [True, False, False] * 3


def test_between_is_lerp_and_nlerp() -> None:
    then = sapien.Pose([0.1, 0.2, 0.3], [1.0, 0.0, 0.0, 0.0])
    angle = math.radians(10.0)
    now = sapien.Pose([0.4, 0.2, 0.0], [math.cos(angle / 2), 0.0, 0.0, math.sin(angle / 2)])
    ends = ((then.p.tolist(), then.q.tolist()), (now.p.tolist(), now.q.tolist()))
    assert np.allclose(_between(*ends, 0.0), then.to_transformation_matrix(), atol=1e-6)
    assert np.allclose(_between(*ends, 1.0), now.to_transformation_matrix(), atol=1e-6)
    half = _between(*ends, 0.5)
    assert np.allclose(half[:3, 3], [0.25, 0.2, 0.15])
    assert np.allclose(half[:3, :3] @ half[:3, :3].T, np.eye(3))  # a rotation
    assert math.degrees(math.atan2(half[1, 0], half[0, 0])) == pytest.approx(5.0)
    # q and -q are one rotation: the nearer is taken, not the long way round
    flipped = (ends[1][0], [-x for x in ends[1][1]])
    assert np.allclose(_between(ends[0], flipped, 0.5), half)


@pytest.mark.parametrize("ticks", [0, MAX_ARM_PHYSICS_TICKS + 1])
def test_arm_physics_ticks_out_of_range_refused(ticks: int) -> None:
    with pytest.raises(ValueError, match="arm_physics_ticks"):
        WorldConfig(arm_physics_ticks=ticks)
