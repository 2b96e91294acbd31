"""``jfusion fuse``: System 1 over consecutive frame pairs of a recording (dataset folder or bag)."""

from __future__ import annotations

import pathlib

import numpy as np

from ..errors import InputError
from ..geometry import se2_xytheta
from ..scan import Rig
from ._structure import StructureConfig, scene_structure

__all__ = ["read_recording", "fuse_recording"]


def read_recording(path):
    """A :class:`jfusion.io.Recording` from a dataset folder, a ROS 1 ``.bag`` or a ROS 2 bag folder."""
    from ..io import read_bag, read_dataset

    p = pathlib.Path(path)
    if p.suffix == ".bag" or (p.is_dir() and (p / "metadata.yaml").exists()):
        return read_bag(p)
    return read_dataset(p)


def fuse_recording(recording, *, out=None, tolerance: float = 0.05, max_pairs: int | None = None,
                   config: StructureConfig = StructureConfig()) -> dict:
    """Run :func:`scene_structure` on each pair of consecutive scan–image frames of a recording.

    Frames are scans paired with their nearest image in time (within ``tolerance`` s); unpaired scans
    and images are reported, not dropped silently. With ``out``, each pair's figure goes to
    ``out/pair_NNNN_consistency.png``.

    Returns:
        a report: per pair the motion (x, y, θ) the image stage used (the scan match, refined
        photometrically when ``motion_refined``), the scan match's own motion, result code and
        Hausdorff distance, the number of inconsistent pixels and the occupancy votes; plus the
        pairing diagnostics.

    Raises:
        InputError: the recording has no camera model, extrinsic or laser height, or fewer than two
            paired frames.
    """
    if recording.camera is None or recording.T_camera_laser is None or recording.laser_height is None:
        raise InputError("recording: fuse needs a camera model, T_camera_laser and laser_height (camera.yaml / rig.yaml)")
    pairing = recording.pair(tolerance=tolerance)
    if len(pairing) < 2:
        raise InputError(f"recording: need two scan–image frames within {tolerance} s, found {len(pairing)}")
    rig = Rig(recording.T_camera_laser, recording.laser_height, recording.mount_offset)
    frames = pairing.pairs[np.argsort(recording.scan_times[pairing.pairs[:, 0]], kind="stable")]
    n = len(frames) - 1 if max_pairs is None else min(len(frames) - 1, int(max_pairs))
    rows = []
    for k in range(n):
        (s1, i1), (s2, i2) = frames[k], frames[k + 1]
        res = scene_structure(recording.scans[s1], recording.images[i1], recording.scans[s2], recording.images[i2],
                              rig=rig, camera1=recording.camera, config=config)
        rows.append({
            "scan1": int(s1), "scan2": int(s2), "image1": int(i1), "image2": int(i2),
            "time1": float(recording.scan_times[s1]), "time2": float(recording.scan_times[s2]),
            "motion_xytheta": np.asarray(se2_xytheta(res.motion)).tolist(),
            "motion_refined": bool(res.motion_refined),
            "scan_match_xytheta": np.asarray(se2_xytheta(res.match.T)).tolist(),
            "match_result": res.match.message, "hausdorff_m": float(res.match.hausdorff),
            "inconsistent_pixels": int(np.asarray(res.inconsistent).sum()),
            "decided_pixels": int(np.asarray(res.evidence).sum()),
            "occupancy_votes": float(np.asarray(res.occupancy).sum()),
        })
        if out is not None:
            from ..io import write_image
            from ._figures import consistency_figure

            outdir = pathlib.Path(out)
            outdir.mkdir(parents=True, exist_ok=True)
            fig = consistency_figure(recording.camera, rig, recording.scans[s2], _rgb(recording.images[i1]),
                                     _rgb(recording.images[i2]), res)
            write_image(outdir / f"pair_{k:04d}_consistency.png", fig[..., ::-1])
    return {
        "source": recording.source,
        "pairs": rows,
        "frames": int(len(frames)),
        "unmatched_scans": pairing.unmatched_scans.tolist(),
        "unmatched_images": pairing.unmatched_images.tolist(),
    }


def _rgb(img) -> np.ndarray:
    a = np.asarray(img)
    return a.astype(np.float32) / 255.0 if a.dtype == np.uint8 else a.astype(np.float32)
