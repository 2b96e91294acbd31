"""Calibration on real data: the ACFR camera + 2D-LiDAR example set (../shared/data/acfr-cam2dlidar,
5 image + scan pairs, 640×480, a chessboard on a vertical board, scan plane parallel to the floor).

The images show a chessboard of 11×8 inner corners (the 7×10 board named for the upstream extrinsic
script is found in none of them); it is the board SOURCE.md gives for the intrinsics script, with
19 mm squares, and the laser confirms the size: the board-plane residual is smallest at 19 mm.

* Pinhole: jfusion against ``cv2.calibrateCamera`` (default flags) on the same detected corners.
* Laser–camera: every board is vertical, so only the planar mode applies (yaw and horizontal
  translation); no reference extrinsic is published, so the checks are the per-pose point-to-plane
  residuals (the upstream tool reports 0.005–0.017 m per pose on a similar rig) and leave-one-out
  prediction of each pose's wall line.
"""

import json

import cv2
import numpy as np
import pytest

from jfusion.calib import Board, board_planes, calibrate_laser_camera, calibrate_pinhole, detect_target, estimate_board_pose, list_images
from jfusion.io import read_pcd

BOARD = Board("chessboard", 11, 8, 0.019)
MARGIN = 0.15  # the white board around the pattern, which the scan crosses (≈0.5 m wide)


@pytest.fixture(scope="module")
def acfr(shared_data):
    root = shared_data / "acfr-cam2dlidar"
    if not root.is_dir():
        pytest.skip("acfr-cam2dlidar is not in ../shared/data")
    det = detect_target(list_images(root / "images"), BOARD)
    assert det.found.all(), det.rejected
    clouds = [np.asarray(read_pcd(f).points, dtype=np.float64) for f in sorted((root / "lasers").glob("*.pcd"))]
    assert len(clouds) == 5
    B = max(c.shape[0] for c in clouds)
    pts, valid = np.zeros((5, B, 3)), np.zeros((5, B), bool)
    for i, c in enumerate(clouds):
        pts[i, : c.shape[0]] = c
        valid[i, : c.shape[0]] = np.linalg.norm(c[:, :2], axis=1) > 0  # no return: written at the origin
    return root, det, pts, valid


@pytest.fixture(scope="module")
def pinhole(acfr):
    _, det, _, _ = acfr
    return calibrate_pinhole(BOARD.object_points(), det.found_points(), image_size=det.image_size)


def test_pinhole_matches_opencv(acfr, pinhole):
    _, det, _, _ = acfr
    obj = [BOARD.object_points().astype(np.float32)] * 5
    img = [p.astype(np.float32).reshape(-1, 1, 2) for p in det.found_points()]
    rms, K, dist, _, _ = cv2.calibrateCamera(obj, img, det.image_size, None, None)
    theta_cv = np.concatenate([[K[0, 0], K[1, 1], K[0, 2], K[1, 2]], dist.ravel()[:5]])
    theta, sd = np.asarray(pinhole.params), np.asarray(pinhole.stddev)
    assert abs(float(pinhole.rms_px) / rms - 1) < 0.01, (float(pinhole.rms_px), rms)
    assert np.all(np.isfinite(sd)) and np.all(sd > 0)
    assert np.all(np.abs(theta - theta_cv) <= 3 * sd), ((theta - theta_cv) / sd)
    assert sd[0] < 5.0 and sd[2] < 5.0  # px: five views still pin the focal length and principal point


def _view_rms(T_board, T_camera_laser, pts, on):
    n, d = (np.asarray(a) for a in board_planes(T_board))
    P = pts @ np.asarray(T_camera_laser.rotation().as_matrix()).T + np.asarray(T_camera_laser.translation())
    r = np.einsum("vbk,vk->vb", P, n) - d[:, None]
    return np.sqrt((r**2 * on).sum(axis=1) / on.sum(axis=1))


def test_planar_laser_camera(acfr, pinhole):
    _, det, pts, valid = acfr
    T, reproj = estimate_board_pose(pinhole.camera, det.found_points(), BOARD.object_points())  # as the CLI does
    assert float(np.max(np.abs(np.asarray(T.translation() - pinhole.T_camera_board.translation())))) < 1e-4
    res = calibrate_laser_camera(T, pts, valid, board_outline=BOARD.outline(MARGIN), mode="planar", names=det.used)
    assert res.mode == "planar" and res.rejected == () and bool(res.converged)
    on = np.asarray(res.on_board)
    # one stretch of the scan per pose: the ≈0.5 m of board it crosses (≈40 returns at ≈0.7° steps)
    assert np.all(on.sum(axis=1) >= 30)
    span = [np.linalg.norm(np.ptp(pts[v, on[v], :2], axis=0)) for v in range(5)]
    assert np.all((np.array(span) > 0.4) & (np.array(span) < 0.6)), span
    # per-pose point-to-plane RMS at the few-mm level (upstream: 0.005–0.017 m per pose)
    view = np.asarray(res.view_rms_m)
    assert np.all(view < 0.012) and float(res.plane_rms_m) < 0.008, view
    np.testing.assert_allclose(_view_rms(T, res.T_camera_laser, pts, on), view, rtol=1e-6)
    sd = np.asarray(res.stddev)
    assert sd[0] < np.radians(0.5) and np.all(sd[1:] < 0.005), sd
    assert float(np.linalg.norm(np.asarray(res.T_camera_laser.translation()))) < 0.3  # a compact rig
    assert {name for name, _, _ in res.fixed} == {"roll", "pitch", "z"}
    # leave one pose out: the other four predict its wall line to within the upstream per-pose level
    for v in range(5):
        keep = on.copy()
        keep[v] = False
        loo = calibrate_laser_camera(T, pts, valid, board_outline=BOARD.outline(MARGIN), mode="planar", on_board=keep, min_views=4)
        assert _view_rms(T, loo.T_camera_laser, pts, on)[v] < 0.017
    # the square size: 19 mm fits the laser better than the 20 mm of the extrinsic script's board
    T20 = type(T).from_rotation_and_translation(T.rotation(), T.translation() * (0.020 / 0.019))
    res20 = calibrate_laser_camera(T20, pts, valid, board_outline=BOARD.outline(MARGIN * 0.020 / 0.019), mode="planar")
    assert float(res20.plane_rms_m) > 1.3 * float(res.plane_rms_m)


def test_cli_laser_camera_planar(acfr, tmp_path):
    from jfusion._cli import main
    from jfusion.io import read_rig

    root = acfr[0]
    board = ["--board", "11x8", "--square", "0.019"]
    assert main(["calibrate", "camera", str(root / "images"), *board, "--out", str(tmp_path / "cam.yaml")]) == 0
    out, rep = tmp_path / "rig.yaml", tmp_path / "rig.json"
    argv = ["calibrate", "laser-camera", "--images", str(root / "images"), "--scans", str(root / "lasers"), "--camera", str(tmp_path / "cam.yaml")]
    assert main([*argv, *board, "--margin", str(MARGIN), "--planar", "--out", str(out), "--json", str(rep)]) == 0
    r = json.loads(rep.read_text())
    assert r["mode"] == "planar" and len(r["views_used"]) == 5 and r["views_rejected"] == []
    assert r["plane_rms_m"] < 0.008 and all(p["plane_rms_m"] < 0.012 for p in r["per_view"])
    assert r["covariance"]["names"] == ["yaw", "x", "y"] and set(r["parameters"]) == {"yaw", "x", "y"}
    assert {f["name"] for f in r["fixed"]} == {"roll", "pitch", "z"}
    rig = read_rig(out)
    assert rig.covariance.names == ("yaw", "x", "y")
    np.testing.assert_allclose(np.asarray(rig.rig.T_camera_laser.as_matrix()), np.asarray(r["T_camera_laser"]), atol=1e-9)
    # the full 6-DoF mode refuses this geometry and says what to do
    assert main([*argv, *board, "--margin", str(MARGIN), "--out", str(tmp_path / "full.yaml")]) != 0
