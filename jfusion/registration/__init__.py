"""Registration as differentiable least squares (optimistix): scan matching, ICP, colour-ICP."""

from ._color_icp import (
    ColorICPConfig as ColorICPConfig,
    ColorICPResult as ColorICPResult,
    color_icp as color_icp,
    knn_candidates as knn_candidates,
)
from ._hausdorff import (
    AnnealSchedule as AnnealSchedule,
    hausdorff_distance as hausdorff_distance,
    match_hausdorff as match_hausdorff,
    point_segment_sqdist as point_segment_sqdist,
    sample_by_length as sample_by_length,
    sample_segments as sample_segments,
    soft_hausdorff as soft_hausdorff,
)
from ._odometry import (
    MATCHERS as MATCHERS,
    SequentialOdometry as SequentialOdometry,
    compose_poses as compose_poses,
    match_scans as match_scans,
    pairwise_odometry as pairwise_odometry,
    relative_poses as relative_poses,
    render_scan as render_scan,
    sequential_odometry as sequential_odometry,
)
from ._plicp import (
    PLICPConfig as PLICPConfig,
    ReferenceLines as ReferenceLines,
    SmallNormal as SmallNormal,
    plicp as plicp,
    reference_lines as reference_lines,
)
from ._posegraph import (
    PoseGraph as PoseGraph,
    PoseGraphResult as PoseGraphResult,
    SlamResult as SlamResult,
    edge_residuals as edge_residuals,
    consistent_loops as consistent_loops,
    find_loop_closures as find_loop_closures,
    make_pose_graph as make_pose_graph,
    optimize_pose_graph as optimize_pose_graph,
    pose_graph_slam as pose_graph_slam,
)
from ._result import (
    RESULTS as RESULTS,
    RegistrationResult2D as RegistrationResult2D,
    gauss_newton_covariance as gauss_newton_covariance,
)

__all__ = [
    "RESULTS",
    "RegistrationResult2D",
    "gauss_newton_covariance",
    "AnnealSchedule",
    "sample_segments",
    "sample_by_length",
    "point_segment_sqdist",
    "hausdorff_distance",
    "soft_hausdorff",
    "match_hausdorff",
    "PLICPConfig",
    "ReferenceLines",
    "SmallNormal",
    "plicp",
    "reference_lines",
    "MATCHERS",
    "match_scans",
    "pairwise_odometry",
    "sequential_odometry",
    "SequentialOdometry",
    "compose_poses",
    "relative_poses",
    "render_scan",
    "PoseGraph",
    "PoseGraphResult",
    "SlamResult",
    "make_pose_graph",
    "edge_residuals",
    "optimize_pose_graph",
    "find_loop_closures",
    "consistent_loops",
    "pose_graph_slam",
    "ColorICPConfig",
    "ColorICPResult",
    "color_icp",
    "knn_candidates",
]
