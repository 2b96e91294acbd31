"""System 1's photometric motion refinement (jfusion.pipelines.refine_motion) on two_cubes."""

import math

import jax
import numpy as np
import pytest

from jfusion import sim
from jfusion.geometry import SE2, se2_xytheta
from jfusion.lines import LineParams, extract_lines
from jfusion.model import LocalModel
from jfusion.pipelines._demo import simulate_two_cubes
from jfusion.pipelines._structure import StructureConfig, refine_motion

# rendering two_cubes and compiling the refinement take ~15 s: the default run covers the
# refinement through test_demo's report (motion.refined, 1 mm), these tests pin its behaviour
pytestmark = pytest.mark.slow

@pytest.fixture(scope="module")
def two_cubes():
    """The world, both rendered frames (no supersampling: the test needs texture, not beauty),
    the model of a noisy scan 1 and the true motion (x, y, θ)."""
    world, scan1, _, frame1, frame2 = simulate_two_cubes(seed=0, supersample=1)
    model = LocalModel.from_lines(extract_lines(scan1, LineParams.for_profile(world.profile)),
                                  laser_height=world.rig.laser_height)
    truth = np.asarray(se2_xytheta(world.T_world_robot(0).inverse() @ world.T_world_robot(1)))
    return world, frame1, frame2, model, truth


@pytest.mark.parametrize("offset", [(0.015, -0.01, 0.15), (-0.01, 0.0, -0.1)])
def test_refine_motion_recovers_the_true_motion(two_cubes, offset):
    # a start 1-1.8 cm / 0.1-0.15° off (the scan matcher's tail on two_cubes is 0.9 cm / 0.1°)
    world, f1, f2, model, truth = two_cubes
    start = truth + np.array([offset[0], offset[1], math.radians(offset[2])])
    T, accepted = refine_motion(SE2.from_xy_theta(*start), model, f1.gray, f2.gray, rig=world.rig,
                                camera1=world.camera)
    y = np.asarray(se2_xytheta(T))
    assert bool(accepted)
    assert np.hypot(*(y[:2] - truth[:2])) < 1e-3
    assert abs(math.degrees(y[2] - truth[2])) < 0.01


def test_refine_motion_keeps_the_start_without_texture(two_cubes):
    # uniform images carry no information: the motion stays where it was
    world, f1, _, model, truth = two_cubes
    flat = np.full(f1.gray.shape, 0.5, np.float32)
    start = truth + np.array([0.01, 0.01, 0.001])
    T, _ = refine_motion(SE2.from_xy_theta(*start), model, flat, flat, rig=world.rig, camera1=world.camera)
    np.testing.assert_allclose(np.asarray(se2_xytheta(T)), start, atol=1e-9)


def test_scan_only_pipeline_option_uses_the_scan_match():
    cfg = StructureConfig(refine_motion=False)
    assert not cfg.refine_motion and StructureConfig().refine_motion
    jax.tree.leaves(cfg.match_schedule)  # hashable static config
    assert sim.two_cubes().profile.noise_abs == LineParams.for_profile("sick_pls").noise_abs
