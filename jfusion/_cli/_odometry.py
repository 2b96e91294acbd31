"""``jfusion odometry``: laser odometry / pose-graph SLAM on a CARMEN log, with the relations metric."""

from __future__ import annotations

import argparse
import json

from ..scan import PROFILES


def register(sub) -> None:
    p = sub.add_parser(
        "odometry",
        help="scan-matching odometry (and pose-graph SLAM) on a CARMEN log, scored against a relations file",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        description=(
            "Match the log's laser scans (FLASER with any beam count, or ROBOTLASER1) scan to keyframe\n"
            "(or, with --mode map, scan to a local map and to the map of earlier visits) with the wheel\n"
            "odometry as the prediction, optionally close loops and optimise the pose graph, and score\n"
            "the trajectory with the relations metric of Kuemmerle et al. (2009).\n"
            "Writes DIR/trajectory.txt (TUM: t x y z qx qy qz qw), DIR/trajectory.png, DIR/map.png and\n"
            "DIR/report.json (relations.trans_mean_m, relations.rot_mean_deg, scans, pairs_per_s, ...).\n\n"
            "examples:\n"
            "  jfusion odometry intel.clf.bz2 --relations intel.relations --out intel_out\n"
            "  jfusion odometry intel.clf.bz2 --relations intel.relations --mode map --out intel_map\n"
            "  jfusion odometry intel.clf.bz2 --relations intel.relations --graph --out intel_slam\n"
            "  jfusion odometry fr079.log --matcher hausdorff --max-scans 500 --out fr079_out"
        ),
    )
    p.add_argument("log", help="CARMEN log (plain, .gz, .bz2 or .xz)")
    p.add_argument("--relations", metavar="REL", help="relations file (t1 t2 x y z roll pitch yaw) for the metric")
    p.add_argument("--matcher", choices=("pl-icp", "hausdorff"), default="pl-icp", help="scan matcher (default pl-icp)")
    p.add_argument("--graph", action="store_true", help="add loop closures and optimise the pose graph")
    p.add_argument("--mode", choices=("sequential", "map", "pairwise"), default="sequential",
                   help="scan to keyframe (default), scan to map (pl-icp; drift removed where the robot "
                        "comes back) or consecutive pairs, batched")
    p.add_argument("--max-scans", type=int, metavar="N", help="use only the first N scans")
    p.add_argument("--map-radius", type=float, metavar="M",
                   help="scan to map: keyframes of an earlier visit within M metres are a scan's map "
                        "(default 3; implies --mode map)")
    p.add_argument("--sensor", choices=sorted(PROFILES),
                   help="the laser's noise model: PL-ICP's covariance weighs each reading by its range "
                        "noise (e.g. urg_04lx: 1 cm, 1 %% beyond 1 m), the hausdorff matcher uses its line "
                        "defaults (default: one noise level for all readings)")
    p.add_argument("--out", metavar="DIR", required=True, help="output folder")
    p.add_argument("--json", action="store_true", help="print the report as JSON")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.set_defaults(func=_run)


def _run(args) -> int:
    from ..pipelines._odometry import run_odometry

    rep = run_odometry(
        args.log,
        out=args.out,
        relations=args.relations,
        matcher=args.matcher,
        graph=args.graph,
        mode=args.mode,
        max_scans=args.max_scans,
        map_radius=args.map_radius,
        sensor=args.sensor,
        progress=not args.quiet,
    )
    if args.json:
        print(json.dumps(rep, indent=2))
        return 0
    print(f"{rep['scans']} scans, {rep['pairs_per_s']:.1f} pairs/s ({rep['matcher']}, {rep['mode']}{', graph' if rep['graph'] else ''})")
    for key, name in (("odometry_relations", "raw odometry"), ("matching_relations", "scan matching"), ("relations", "estimate")):
        if key in rep:
            m = rep[key]
            print(f"{name:>14}: {m['trans_mean_m']:.4f} ± {m['trans_std_m']:.4f} m, {m['rot_mean_deg']:.3f} ± {m['rot_std_deg']:.3f} deg ({m['count']} relations)")
    print(f"outputs in {args.out}")
    return 0
