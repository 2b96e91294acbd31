"""``jfusion fuse`` over a recording written as a dataset folder (the two_cubes frames)."""

import json
import subprocess
import sys

import jax
import numpy as np
import pytest

from jfusion import io, sim
from jfusion.geometry import se2_xytheta


@pytest.fixture(scope="module")
def two_cubes_folder(tmp_path_factory):
    world = sim.two_cubes()
    keys = jax.random.split(jax.random.PRNGKey(7), 2)
    scans = tuple(sim.simulate_scan(world.scene, world.T_world_laser(i), world.profile, key=keys[i], timestamp=float(i))
                  for i in range(2))
    images = tuple(sim.to_uint8(sim.render(world.scene, world.camera, world.T_world_camera(i)).rgb) for i in range(2))
    rec = io.Recording(scans=scans, scan_times=np.array([0.0, 1.0]), images=images, image_times=np.array([0.01, 1.01]),
                       camera=world.camera, T_camera_laser=world.rig.T_camera_laser,
                       laser_height=float(world.rig.laser_height))
    root = tmp_path_factory.mktemp("run")
    io.write_dataset(root / "run", rec)
    truth = np.asarray(se2_xytheta(world.T_world_robot(0).inverse() @ world.T_world_robot(1)))
    return root / "run", truth


def _fuse(*args):
    return subprocess.run([sys.executable, "-m", "jfusion._cli", "fuse", *map(str, args)],
                          capture_output=True, text=True, timeout=900)


def test_fuse_runs_system1_on_consecutive_pairs(two_cubes_folder, tmp_path):
    folder, truth = two_cubes_folder
    proc = _fuse(folder, "--out", tmp_path / "out")
    assert proc.returncode == 0, proc.stderr[-3000:]
    report = json.loads((tmp_path / "out" / "report.json").read_text())
    assert report["frames"] == 2 and len(report["pairs"]) == 1
    assert report["unmatched_scans"] == [] and report["unmatched_images"] == []
    pair = report["pairs"][0]
    for key in ("scan_match_xytheta", "motion_xytheta"):  # the laser's match; the motion the images used
        est = np.asarray(pair[key])
        assert np.hypot(*(est[:2] - truth[:2])) < 0.02 and abs(est[2] - truth[2]) < np.radians(0.5), key
    assert isinstance(pair["motion_refined"], bool)
    assert pair["inconsistent_pixels"] > 1000 and pair["occupancy_votes"] > 0
    assert (tmp_path / "out" / "pair_0000_consistency.png").stat().st_size > 0


def test_fuse_without_calibration_is_a_clean_error(two_cubes_folder, tmp_path):
    folder, _ = two_cubes_folder
    bare = tmp_path / "bare"
    bare.mkdir()
    (bare / "images").mkdir()
    for f in (folder / "images").iterdir():
        (bare / "images" / f.name).write_bytes(f.read_bytes())
    (bare / "scans.carmen").write_bytes((folder / "scans.carmen").read_bytes())
    proc = _fuse(bare, "--out", tmp_path / "out2")
    assert proc.returncode == 1
    assert "camera model" in proc.stderr and "Traceback" not in proc.stderr
