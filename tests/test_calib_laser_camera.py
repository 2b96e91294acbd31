"""Laser–camera extrinsic: closed form on exact data, full pipeline on the simulated rig (pose
estimation from noisy corners, automatic point selection, LM) against the truth, rejection reports,
degenerate geometry, and residual consistency on the ACFR real set."""

import jax
import jax.numpy as jnp
import jaxlie
import numpy as np
import pytest

from jfusion.calib import (
    Board,
    board_planes,
    calibrate_laser_camera,
    default_sim_camera,
    estimate_board_pose,
    laser_camera_closed_form,
    synthetic_laser_camera,
)
from jfusion.errors import DegenerateError, InputError

BOARD = Board("chessboard", 8, 6, 0.09)
OUTLINE = BOARD.outline(0.06 + 0.09)


@pytest.fixture(scope="module")
def sim():
    return synthetic_laser_camera(jax.random.PRNGKey(0))


@pytest.fixture(scope="module")
def poses(sim):
    return estimate_board_pose(default_sim_camera(), sim.views.image_points, sim.views.object_points)


def _errors(T, T_true):
    d = T.inverse() @ T_true
    return float(np.degrees(np.linalg.norm(np.asarray(d.rotation().log())))), float(np.linalg.norm(np.asarray(T.translation() - T_true.translation())))


def test_board_pose_estimation(sim, poses):
    T, rms = poses
    assert float(jnp.max(rms)) < 0.5  # corner noise 0.2 px
    dt = np.linalg.norm(np.asarray(T.translation() - sim.views.T_camera_board.translation()), axis=1)
    assert dt.max() < 0.005


def test_closed_form_is_exact_without_noise(sim):
    n, d = board_planes(sim.views.T_camera_board)
    # exact on-board points: intersect each beam with the true board plane, in the laser frame
    R = np.asarray(sim.T_camera_laser.rotation().as_matrix())
    t = np.asarray(sim.T_camera_laser.translation())
    n_l = np.asarray(n) @ R  # R^T n
    d_l = np.asarray(d) - np.asarray(n) @ t
    pts = np.asarray(sim.laser_points)
    on = np.asarray(sim.on_board)
    u = pts / np.maximum(np.linalg.norm(pts, axis=-1, keepdims=True), 1e-9)
    lam = d_l[:, None] / np.where(on, np.einsum("vbk,vk->vb", u, n_l), 1.0)
    exact = u * lam[..., None]
    T = laser_camera_closed_form(n, d, jnp.asarray(exact), jnp.asarray(on))
    rot, tr = _errors(T, sim.T_camera_laser)
    assert rot < 1e-6 and tr < 1e-8


def test_sim_recovers_extrinsic(sim, poses):
    T, _ = poses
    res = calibrate_laser_camera(T, sim.laser_points, sim.laser_valid, board_outline=OUTLINE)
    rot, tr = _errors(res.T_camera_laser, sim.T_camera_laser)
    assert rot <= 0.2 and tr <= 0.005, (rot, tr)
    assert res.rejected == () and bool(jnp.all(res.views_used))
    # automatic selection equals the truth up to a few edge beams
    sel, tru = np.asarray(res.on_board), np.asarray(sim.on_board)
    assert (sel & ~tru).sum() == 0 and (~sel & tru).sum() <= 0.05 * tru.sum()
    # plane residual RMS is the URG-04LX noise level at 0.7–1.4 m (1–1.4 cm) plus the board pose error
    assert 0.007 < float(res.plane_rms_m) < 0.02
    # the covariance is that of the weighted LS: errors within a few sigma
    assert rot < np.degrees(5 * np.linalg.norm(np.asarray(res.stddev[:3])))


def test_views_without_board_are_rejected(sim, poses):
    T, _ = poses
    pts = np.asarray(sim.laser_points).copy()
    valid = np.asarray(sim.laser_valid).copy()
    valid[3] &= ~np.asarray(sim.on_board)[3]  # the board is invisible to the laser in view 3
    res = calibrate_laser_camera(T, pts, valid, board_outline=OUTLINE, names=[f"p{i}" for i in range(20)])
    assert [n for n, _ in res.rejected] == ["p3"]
    assert not bool(res.views_used[3])
    rot, tr = _errors(res.T_camera_laser, sim.T_camera_laser)
    assert rot <= 0.3 and tr <= 0.006


def test_all_vertical_boards_are_degenerate(sim):
    # boards whose normals all lie in the horizontal plane of the camera: the height is unobservable
    n = jnp.array([[np.sin(a), 0.0, np.cos(a)] for a in np.linspace(-0.6, 0.6, 6)])
    R = [jnp.stack([jnp.cross(jnp.array([0.0, 1, 0]), ni), jnp.array([0.0, 1, 0]), ni], axis=1) for ni in n]
    T = jaxlie.SE3.from_rotation_and_translation(jaxlie.SO3.from_matrix(jnp.stack(R)), 1.5 * n)
    pts = np.zeros((6, 10, 3))
    pts[:, :, 0] = 1.5
    pts[:, :, 1] = np.linspace(-0.2, 0.2, 10)
    with pytest.raises(DegenerateError, match="directions.*planar"):
        calibrate_laser_camera(T, pts, board_outline=OUTLINE, on_board=np.ones((6, 10), bool))


# ----------------------------------------------------------------------------------------------
# planar mode: vertical boards, horizontal scan plane


def _vertical_board_rig(seed, n_views=8, sigma=0.01):
    """Vertical boards (normals ⟂ the vertical u) seen by a camera pitched 4° and rolled 1.5°
    against the vertical, and cut by a horizontal scan (yaw 2°, laser 6 cm behind, 2 cm left,
    12 cm above the camera); ranges with σ noise, board poses off by ~0.05° / 1 mm."""
    from jfusion.calib import level_frame

    R_tilt = np.asarray(jaxlie.SO3.from_rpy_radians(np.radians(1.5), np.radians(4.0), 0.0).as_matrix())
    up = R_tilt @ np.array([0.0, -1.0, 0.0])
    R0 = level_frame(up)
    yaw, x, y, z0 = np.radians(2.0), -0.06, 0.02, 0.12
    c, s = np.cos(yaw), np.sin(yaw)
    R_cl = R0 @ np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])
    t_cl = R0 @ np.array([x, y, z0])
    rng = np.random.default_rng(seed)
    phi = np.linspace(-0.7, 0.7, n_views) + 0.05 * rng.standard_normal(n_views)
    dist = rng.uniform(0.7, 1.4, n_views)
    lateral = rng.uniform(-0.1, 0.1, n_views)
    lo, hi = OUTLINE.min(axis=0), OUTLINE.max(axis=0)
    centre_b = np.array([(lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, 0.0])
    Rs, ts = [], []
    for p, dd, sh in zip(phi, dist, lateral):
        zb = np.array([np.cos(p), np.sin(p), 0.0])  # level frame: normal away from the camera
        xb = np.array([np.sin(p), -np.cos(p), 0.0])
        Rb = R0 @ np.stack([xb, np.cross(zb, xb), zb], axis=1)  # board Y points down
        centre = R0 @ (dd * zb - sh * xb + np.array([0.0, 0.0, z0 + 0.05]))
        Rs.append(Rb)
        ts.append(centre - Rb @ centre_b)
    Rs, ts = np.stack(Rs), np.stack(ts)
    T_true = jaxlie.SE3.from_rotation_and_translation(jaxlie.SO3.from_matrix(jnp.asarray(Rs)), jnp.asarray(ts))
    # scan: beams over 270°, exact hits on the board rectangle, else a far curved background
    ang = np.radians(np.arange(-135.0, 135.0, 0.5))
    dirs = np.stack([np.cos(ang), np.sin(ang), np.zeros_like(ang)], axis=1)
    r = 3.0 + 0.5 * np.sin(3 * ang)[None].repeat(n_views, 0)
    on = np.zeros(r.shape, bool)
    for v in range(n_views):
        n = Rs[v][:, 2]
        lam = (n @ ts[v] - n @ t_cl) / (dirs @ R_cl.T @ n)
        local = (lam[:, None] * dirs @ R_cl.T + t_cl - ts[v]) @ Rs[v][:, :2]
        inside = (lam > 0) & np.all((local >= lo) & (local <= hi), axis=1)
        r[v] = np.where(inside, lam, r[v])
        on[v] = inside
    r = r + sigma * rng.standard_normal(r.shape)
    pts = r[..., None] * dirs
    dT = jaxlie.SE3.exp(jnp.asarray(np.concatenate([1e-3 * rng.standard_normal((n_views, 3)), np.radians(0.05) * rng.standard_normal((n_views, 3))], axis=1)))
    T_cl = jaxlie.SE3.from_rotation_and_translation(jaxlie.SO3.from_matrix(jnp.asarray(R_cl)), jnp.asarray(t_cl))
    return dict(T_board=T_true @ dT, T_board_true=T_true, points=pts, on=on, truth=(yaw, x, y, z0), T_camera_laser=T_cl, up=up)


@pytest.fixture(scope="module")
def vertical_rig():
    return _vertical_board_rig(3)


def test_planar_mode_recovers_yaw_and_horizontal_translation(vertical_rig):
    T, pts, on, up, T_true = (vertical_rig[k] for k in ("T_board", "points", "on", "up", "T_camera_laser"))
    yaw, x, y, z0 = vertical_rig["truth"]
    res = calibrate_laser_camera(T, pts, board_outline=OUTLINE, mode="planar", vertical_offset=z0)
    assert res.mode == "planar" and res.parameter_names == ("yaw", "x", "y") and res.rejected == ()
    # automatic selection finds the board returns
    sel = np.asarray(res.on_board)
    assert (sel & ~on).sum() == 0 and (~sel & on).sum() <= 0.05 * on.sum()
    err = np.asarray(res.params) - np.array([yaw, x, y])
    sd = np.asarray(res.stddev)
    assert np.all(np.abs(err) < 4 * sd), (err, sd)
    assert abs(np.degrees(err[0])) < 0.2 and np.all(np.abs(err[1:]) < 0.005), err
    # the vertical from the normals and the full extrinsic
    laser_z = np.asarray(res.T_camera_laser.rotation().as_matrix())[:, 2]
    assert np.degrees(np.arccos(min(1.0, float(laser_z @ up)))) < 0.2
    rot, tr = _errors(res.T_camera_laser, T_true)
    assert rot < 0.25 and tr < 0.006, (rot, tr)
    # residual at the simulated range noise (1 cm) plus the board-pose error
    assert 0.008 < float(res.plane_rms_m) < 0.013
    fixed = {name: value for name, value, _ in res.fixed}
    assert fixed == {"roll": 0.0, "pitch": 0.0, "z": z0}
    assert float(np.asarray(res.T_camera_laser.translation()) @ laser_z) == pytest.approx(z0, abs=1e-9)
    # "auto" picks the planar mode for this geometry and says so
    auto = calibrate_laser_camera(T, pts, board_outline=OUTLINE, mode="auto", vertical_offset=z0)
    assert auto.mode == "planar"
    np.testing.assert_allclose(np.asarray(auto.params), np.asarray(res.params), atol=1e-9)


def test_full_mode_on_vertical_boards_points_to_planar(vertical_rig):
    T, pts = vertical_rig["T_board"], vertical_rig["points"]
    with pytest.raises(DegenerateError, match="mode='planar'"):
        calibrate_laser_camera(T, pts, board_outline=OUTLINE)


def test_planar_closed_form_is_exact_without_noise():
    from jfusion.calib import laser_camera_planar_closed_form, level_frame, vertical_from_normals

    rig = _vertical_board_rig(3, sigma=0.0)
    n, d = board_planes(rig["T_board_true"])
    up, tilt = vertical_from_normals(n)
    assert tilt < 1e-6 and np.degrees(np.arccos(min(1.0, float(up @ rig["up"])))) < 1e-6
    yaw, x, y, z0 = rig["truth"]
    q = laser_camera_planar_closed_form(n, d, jnp.asarray(rig["points"]), jnp.asarray(rig["on"]), level_frame(up), z0=z0)
    np.testing.assert_allclose(np.asarray(q), [yaw, x, y], atol=1e-9)


def test_planar_mode_rejects_tilted_boards(sim, poses):
    with pytest.raises(InputError, match="not all vertical"):
        calibrate_laser_camera(poses[0], sim.laser_points, sim.laser_valid, board_outline=OUTLINE, mode="planar")
