"""``jfusion calibrate camera|omni|laser-camera``: target-based calibration with a JSON report."""

from __future__ import annotations

import argparse
import json
import math
import os
import sys

_EXAMPLES = """\
examples:
  jfusion calibrate camera shots/ --pattern chessboard --board 9x6 --square 0.025 --out cam.yaml
  jfusion calibrate camera "shots/*.png" --board 9x6 --square 0.025 --out cam.yaml --json report.json
  jfusion calibrate camera --sim --out cam.yaml --json report.json        built-in synthetic views
  jfusion calibrate omni fisheye/ --board 8x6 --square 0.117 --out calib_results.txt
  jfusion calibrate laser-camera --images img/ --scans scans/ --camera cam.yaml --board 11x8 \\
      --square 0.019 --out rig.yaml --json report.json
  jfusion calibrate laser-camera --sim --out rig.yaml --json report.json
  jfusion calibrate laser-camera --images img/ --scans lasers/ --camera cam.yaml --board 11x8 \\
      --square 0.019 --margin 0.15 --planar --out rig.yaml --json report.json
      vertical boards and a horizontal scan: yaw and horizontal translation only

COLSxROWS counts inner corners (chessboard) or circles (circle grids), as in OpenCV. IMAGES is a
folder or a glob. Views where the target (or, for laser-camera, the board in the scan) is not found
are listed under views_rejected in the report, never dropped silently.
"""


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "calibrate",
        help="calibrate a camera, an omnidirectional camera or the laser-camera extrinsic",
        description="Target-based calibration: pinhole intrinsics + OpenCV distortion, Scaramuzza's "
        "omnidirectional model (OCamCalib), or the laser-camera extrinsic from the board-plane "
        "constraint; every result with its covariance.",
        epilog=_EXAMPLES,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    sub = p.add_subparsers(dest="target", metavar="TARGET")

    def common(q, images: bool):
        if images:
            q.add_argument("images", nargs="?", help="folder or glob of images (not needed with --sim)")
        q.add_argument("--pattern", choices=("chessboard", "circles", "acircles"), default="chessboard")
        q.add_argument("--board", default="9x6", help="COLSxROWS inner corners / circles (default 9x6)")
        q.add_argument("--square", type=float, default=0.025, help="square side or circle spacing (m)")
        q.add_argument("--out", required=True, help="output calibration file")
        q.add_argument("--json", metavar="FILE", help="write the report as JSON")
        q.add_argument("--sim", action="store_true", help="run on the built-in synthetic data set with known truth")

    for name, helptext in (("camera", "pinhole + OpenCV distortion"), ("omni", "omnidirectional (Scaramuzza/OCamCalib)")):
        q = sub.add_parser(name, help=helptext, epilog=_EXAMPLES, formatter_class=argparse.RawDescriptionHelpFormatter)
        common(q, True)
        q.set_defaults(func=_run_camera if name == "camera" else _run_omni)
    q = sub.add_parser("laser-camera", help="extrinsic T_camera_laser from board views and scans", epilog=_EXAMPLES, formatter_class=argparse.RawDescriptionHelpFormatter)
    common(q, False)
    q.add_argument("--images", help="folder or glob of images, paired in order with --scans")
    q.add_argument("--scans", help="folder or glob of scans (.pcd point clouds in the laser frame)")
    q.add_argument("--camera", help="camera calibration file (OpenCV/ROS YAML or OCamCalib)")
    q.add_argument("--margin", type=float, default=None, help="board border beyond the outer corners (m; default one square)")
    q.add_argument("--laser-height", type=float, default=0.3, help="scan-plane height above the floor written to rig.yaml (m; not estimated here)")
    q.add_argument(
        "--mode",
        choices=("full", "planar", "auto"),
        default="full",
        help="full: 6-DoF extrinsic (boards tilted about different axes); planar: vertical boards and a horizontal "
        "scan plane, yaw and horizontal translation only; auto: planar when the boards leave the full problem "
        "degenerate (default full)",
    )
    q.add_argument("--planar", dest="mode", action="store_const", const="planar", help="same as --mode planar")
    q.add_argument(
        "--vertical-offset",
        type=float,
        default=0.0,
        help="planar mode: height of the laser origin above the camera centre along the vertical (m), "
        "unobservable with vertical boards and taken as given (default 0)",
    )
    q.set_defaults(func=_run_laser_camera)
    p.set_defaults(func=lambda a: (p.print_help(), 2)[1])


def _progress():
    if sys.stderr.isatty():
        from tqdm import tqdm

        return lambda it: tqdm(it, desc="detect", file=sys.stderr)
    return None


def _cov(matrix, names):
    import numpy as np

    from ..io import Covariance

    m = np.asarray(matrix, dtype=np.float64)
    return Covariance(0.5 * (m + m.T), tuple(names))


def _cov_json(matrix, names):
    import numpy as np

    m = np.asarray(matrix, dtype=np.float64)
    return {"names": list(names), "matrix": (0.5 * (m + m.T)).tolist(), "std": np.sqrt(np.abs(np.diag(m))).tolist()}


def _finish(report: dict, args) -> int:
    text = json.dumps(report, indent=2, allow_nan=True)
    if args.json:
        with open(args.json, "w", encoding="utf-8") as fh:
            fh.write(text + "\n")
    keys = ("rms_px", "plane_rms_m", "truth_error")
    print(json.dumps({k: report[k] for k in keys if k in report}))
    if report.get("views_rejected"):
        for r in report["views_rejected"]:
            print(f"rejected {r['name']}: {r['reason']}", file=sys.stderr)
    return 0


def _detect(args):
    from ..calib import detect_target, list_images, parse_board
    from ..errors import InputError

    if not args.images:
        raise InputError("IMAGES: give a folder or glob of images (or --sim)")
    board = parse_board(args.board, pattern=args.pattern, square=args.square)
    det = detect_target(list_images(args.images), board, progress=_progress())
    return board, det


def _run_camera(args) -> int:
    import numpy as np

    from ..calib import PINHOLE_PARAMS, calibrate_pinhole, synthetic_pinhole_problem
    from ..io import CameraCalibration, write_opencv_camera

    report: dict = {}
    if args.sim:
        import jax

        truth, views = synthetic_pinhole_problem(jax.random.PRNGKey(0))
        obj, pts = np.asarray(views.object_points), np.asarray(views.image_points)
        names = [f"sim{i}" for i in range(pts.shape[0])]
        size, rejected = (truth.width, truth.height), []
    else:
        board, det = _detect(args)
        obj, pts, size = board.object_points(), det.found_points(), det.image_size
        names, rejected = list(det.used), list(det.rejected)
    res = calibrate_pinhole(obj, pts, image_size=size)
    cam = res.camera
    write_opencv_camera(args.out, CameraCalibration(camera=cam, covariance=_cov(res.covariance, PINHOLE_PARAMS), rms=float(res.rms_px)))
    report.update(
        rms_px=float(res.rms_px),
        views_used=names,
        views_rejected=[{"name": n, "reason": r} for n, r in rejected],
        per_view=[{"name": n, "rms_px": float(e)} for n, e in zip(names, np.asarray(res.view_rms_px))],
        covariance=_cov_json(res.covariance, PINHOLE_PARAMS),
        camera={"fx": float(cam.fx), "fy": float(cam.fy), "cx": float(cam.cx), "cy": float(cam.cy), "dist": np.asarray(cam.dist).tolist(), "width": cam.width, "height": cam.height},
        iterations=int(res.num_steps),
        converged=bool(res.converged),
    )
    if args.sim:
        report["truth_error"] = {"focal_rel": float(max(abs(float(cam.fx) / float(truth.fx) - 1), abs(float(cam.fy) / float(truth.fy) - 1)))}
    return _finish(report, args)


def _run_omni(args) -> int:
    import numpy as np
    import yaml

    from ..calib import OMNI_PARAMS, calibrate_omni
    from ..errors import InputError
    from ..io import CameraCalibration, write_ocamcalib

    if args.sim:
        raise InputError("--sim: the omni calibration has no built-in data set; give IMAGES")
    board, det = _detect(args)
    res = calibrate_omni(board.object_points(), det.found_points(), image_size=det.image_size)
    cam = res.camera
    write_ocamcalib(args.out, CameraCalibration(camera=cam, covariance=_cov(res.covariance, OMNI_PARAMS), rms=float(res.rms_px)))
    stem = os.path.splitext(args.out)[0]
    doc = {
        "camera_model": "ocamcalib",
        "taylor_coefficient": np.asarray(cam.poly).tolist(),
        "distortion_center": [float(cam.xc), float(cam.yc)],
        "stretch_matrix": [[float(cam.c), float(cam.d)], [float(cam.e), 1.0]],
        "inverse_poly": np.asarray(cam.invpol).tolist(),
        "image_size": [cam.height, cam.width],
        "rms_px": float(res.rms_px),
        "parameter_names": list(OMNI_PARAMS),
        "parameter_covariance": np.asarray(_cov(res.covariance, OMNI_PARAMS).matrix).tolist(),
    }
    with open(stem + ".yaml", "w", encoding="utf-8") as fh:
        yaml.safe_dump(doc, fh, default_flow_style=None, sort_keys=False)
    names = list(det.used)
    report = dict(
        rms_px=float(res.rms_px),
        linear_rms_px=float(res.linear_rms_px),
        views_used=names,
        views_rejected=[{"name": n, "reason": r} for n, r in det.rejected],
        per_view=[{"name": n, "rms_px": float(e)} for n, e in zip(names, np.asarray(res.view_rms_px))],
        covariance=_cov_json(res.covariance, OMNI_PARAMS),
        iterations=int(res.num_steps),
        converged=bool(res.converged),
        yaml=stem + ".yaml",
    )
    return _finish(report, args)


def _run_laser_camera(args) -> int:
    import jax
    import numpy as np

    from ..calib import calibrate_laser_camera, default_sim_camera, estimate_board_pose, parse_board, synthetic_laser_camera
    from ..errors import InputError
    from ..io import RigCalibration, read_camera, read_pcd, write_rig
    from ..scan import Rig

    rejected: list = []
    if args.sim:
        sim = synthetic_laser_camera(jax.random.PRNGKey(0))
        board = parse_board("8x6", square=0.09)
        margin = 0.06 + 0.09
        T, _ = estimate_board_pose(default_sim_camera(), sim.views.image_points, sim.views.object_points)
        pts, valid = np.asarray(sim.laser_points), np.asarray(sim.laser_valid)
        names = [f"sim{i}" for i in range(pts.shape[0])]
    else:
        from ..calib import detect_target, list_images

        for k in ("images", "scans", "camera"):
            if not getattr(args, k):
                raise InputError(f"--{k}: required (or use --sim)")
        board = parse_board(args.board, pattern=args.pattern, square=args.square)
        margin = args.square if args.margin is None else args.margin
        imgs = list_images(args.images)
        scans = sorted(_scan_files(args.scans))
        if len(imgs) != len(scans):
            raise InputError(f"--images/--scans: {len(imgs)} images but {len(scans)} scans; they are paired in order")
        camera = read_camera(args.camera).camera
        det = detect_target(imgs, board, progress=_progress())
        rejected = list(det.rejected)
        keep = np.flatnonzero(det.found)
        if keep.size == 0:
            raise InputError("--images: the board was found in no image")
        T, _ = estimate_board_pose(camera, det.points[keep], board.object_points())
        clouds = [np.asarray(read_pcd(scans[i]).points, dtype=np.float64) for i in keep]
        B = max(c.shape[0] for c in clouds)
        pts = np.zeros((keep.size, B, 3))
        valid = np.zeros((keep.size, B), bool)
        for j, c in enumerate(clouds):
            pts[j, : c.shape[0]] = c[:, :3]
            # beams without a return are NaN or written at the origin
            valid[j, : c.shape[0]] = np.all(np.isfinite(c[:, :3]), axis=1) & (np.linalg.norm(c[:, :2], axis=1) > 0)
        names = [os.path.basename(str(imgs[i])) for i in keep]
    res = calibrate_laser_camera(
        T, pts, valid, board_outline=board.outline(margin), names=names, min_views=3 if not args.sim else 5, mode=args.mode, vertical_offset=args.vertical_offset
    )
    names_cov = res.parameter_names
    rig = Rig(res.T_camera_laser, args.laser_height)
    write_rig(args.out, RigCalibration(rig=rig, covariance=_cov(res.covariance, names_cov)))
    used = np.asarray(res.views_used)
    report = dict(
        plane_rms_m=float(res.plane_rms_m),
        views_used=[n for n, u in zip(names, used) if u],
        views_rejected=[{"name": n, "reason": r} for n, r in rejected + list(res.rejected)],
        per_view=[{"name": n, "plane_rms_m": (None if not math.isfinite(float(e)) else float(e)), "points": int(c)} for n, e, c in zip(names, np.asarray(res.view_rms_m), np.asarray(res.on_board).sum(axis=1))],
        mode=res.mode,
        parameters=dict(zip(names_cov, np.asarray(res.params).tolist())),
        covariance=_cov_json(res.covariance, names_cov),
        fixed=[{"name": n, "value": v, "reason": why} for n, v, why in res.fixed],
        T_camera_laser=np.asarray(res.T_camera_laser.as_matrix()).tolist(),
        iterations=int(res.num_steps),
        converged=bool(res.converged),
    )
    if args.sim:
        d = res.T_camera_laser.inverse() @ sim.T_camera_laser
        report["truth_error"] = {
            "rotation_deg": float(np.degrees(np.linalg.norm(np.asarray(d.rotation().log())))),
            "translation_m": float(np.linalg.norm(np.asarray(res.T_camera_laser.translation() - sim.T_camera_laser.translation()))),
        }
    return _finish(report, args)


def _scan_files(spec) -> list[str]:
    import glob

    from ..errors import InputError

    if os.path.isdir(str(spec)):
        files = [os.path.join(str(spec), f) for f in os.listdir(str(spec)) if f.lower().endswith(".pcd")]
    else:
        files = glob.glob(str(spec))
    if not files:
        raise InputError(f"--scans: no .pcd files found for {spec!r}")
    return files
