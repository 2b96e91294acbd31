"""Calibration: target detection, pinhole and omnidirectional intrinsics, laser–camera extrinsic,
joint calibration of all of them, and targetless refinement of the extrinsic from natural frames.

All solves are optimistix least-squares problems; the pinhole and omnidirectional refinements use
:class:`SchurLeastSquares`, a lineax solver that eliminates the per-view pose blocks (Schur
complement), and every result carries its covariance.
"""

from ._covariance import (
    NormalBlocks as NormalBlocks,
    SchurLeastSquares as SchurLeastSquares,
    arrow_residuals as arrow_residuals,
    dense_covariance as dense_covariance,
    normal_blocks as normal_blocks,
    schur_covariance as schur_covariance,
)
from ._laser_camera import (
    FULL_PARAMS as FULL_PARAMS,
    PLANAR_PARAMS as PLANAR_PARAMS,
    LaserCameraCalibration as LaserCameraCalibration,
    board_planes as board_planes,
    calibrate_laser_camera as calibrate_laser_camera,
    estimate_board_pose as estimate_board_pose,
    laser_camera_closed_form as laser_camera_closed_form,
    laser_camera_planar_closed_form as laser_camera_planar_closed_form,
    level_frame as level_frame,
    select_board_points as select_board_points,
    vertical_from_normals as vertical_from_normals,
)
from ..losses import AbstractLoss as AbstractLoss, CauchyLoss as CauchyLoss, HuberLoss as HuberLoss, SquaredLoss as SquaredLoss
from ._omni import (
    OMNI_PARAMS as OMNI_PARAMS,
    OmniCalibration as OmniCalibration,
    calibrate_omni as calibrate_omni,
    corner_agreement as corner_agreement,
    mapping_error as mapping_error,
    omni_linear_init as omni_linear_init,
    omni_residuals as omni_residuals,
)
from ._pinhole import (
    PINHOLE_PARAMS as PINHOLE_PARAMS,
    PinholeCalibration as PinholeCalibration,
    calibrate_pinhole as calibrate_pinhole,
    calibrate_pinhole_batch as calibrate_pinhole_batch,
    default_solver as default_solver,
    homography_dlt as homography_dlt,
    pinhole_residuals as pinhole_residuals,
    project_opencv as project_opencv,
    rodrigues as rodrigues,
    zhang_init as zhang_init,
)
from ._synthetic import (
    SyntheticLaserCamera as SyntheticLaserCamera,
    SyntheticViews as SyntheticViews,
    chessboard_points as chessboard_points,
    default_sim_camera as default_sim_camera,
    random_board_poses as random_board_poses,
    synthetic_laser_camera as synthetic_laser_camera,
    synthetic_pinhole_problem as synthetic_pinhole_problem,
    synthetic_views as synthetic_views,
)
from ._joint import JOINT_EXTRA_PARAMS as JOINT_EXTRA_PARAMS, JointCalibration as JointCalibration, calibrate_joint as calibrate_joint
from ._targetless import (
    SyntheticTargetless as SyntheticTargetless,
    TargetlessFrames as TargetlessFrames,
    TargetlessResult as TargetlessResult,
    extrinsic_error as extrinsic_error,
    photometric_score as photometric_score,
    refine_extrinsic_targetless as refine_extrinsic_targetless,
    synthetic_targetless_sequence as synthetic_targetless_sequence,
)
from ._targets import Board as Board, Detections as Detections, detect_target as detect_target, list_images as list_images, parse_board as parse_board

__all__ = [
    "AbstractLoss", "Board", "CauchyLoss", "Detections", "HuberLoss", "LaserCameraCalibration", "NormalBlocks",
    "OMNI_PARAMS", "OmniCalibration", "PINHOLE_PARAMS", "PinholeCalibration", "SchurLeastSquares", "SquaredLoss",
    "SyntheticLaserCamera", "SyntheticViews", "arrow_residuals", "board_planes", "calibrate_laser_camera",
    "calibrate_omni", "calibrate_pinhole", "corner_agreement", "calibrate_pinhole_batch", "chessboard_points", "default_sim_camera",
    "default_solver", "dense_covariance", "detect_target", "estimate_board_pose", "homography_dlt",
    "laser_camera_closed_form", "list_images", "mapping_error", "normal_blocks", "omni_linear_init",
    "omni_residuals", "parse_board", "pinhole_residuals", "project_opencv", "random_board_poses", "rodrigues",
    "schur_covariance", "select_board_points", "synthetic_laser_camera", "synthetic_pinhole_problem",
    "synthetic_views", "zhang_init",
    "JOINT_EXTRA_PARAMS", "JointCalibration", "calibrate_joint",
    "SyntheticTargetless", "TargetlessFrames", "TargetlessResult", "extrinsic_error", "photometric_score",
    "refine_extrinsic_targetless", "synthetic_targetless_sequence",
    "FULL_PARAMS", "PLANAR_PARAMS", "laser_camera_planar_closed_form", "level_frame", "vertical_from_normals",
]
