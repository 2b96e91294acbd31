"""Batched and sequential laser odometry on a synthetic sequence with known poses, scan to map
against scan to keyframe on a synthetic loop, the matcher registry (PL-ICP and Hausdorff by name,
same result type), the pose helpers, the ``jfusion odometry`` pipeline on the first scans of the
Intel log, and (slow) the whole Intel log, scan to keyframe + pose graph and scan to map."""

import json
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jfusion import geometry
from jfusion.errors import InputError
from jfusion.registration import (
    RESULTS,
    PLICPConfig,
    RegistrationResult2D,
    compose_poses,
    match_scans,
    pairwise_odometry,
    relative_poses,
    sequential_odometry,
)
from jfusion.scan import SICK_PLS, URG_04LX, SensorProfile
from test_plicp import ROOM, _free, make_scan

SICK_1CM = SensorProfile(**{**SICK_PLS.__dict__, "name": "sick_1cm", "noise_abs": 0.01})


def _sequence(profile, n, seed):
    """A smooth path through the room (≈ 5 cm, 2° per scan), scans and noisy odometry increments."""
    rng = np.random.default_rng(seed)
    t = np.linspace(0, 1, n)
    path = np.stack([-2.5 + 4.0 * t, -2.1 + 0.4 * np.sin(2 * math.pi * t), 0.6 * np.sin(2 * math.pi * t)], -1)
    assert all(_free(p) for p in path)
    scans = [make_scan(profile, ROOM, p, rng) for p in path]
    d = relative_poses(path)
    odo = d + rng.normal(0, (0.01, 0.01, math.radians(0.5)), d.shape)
    return jax.tree.map(lambda *a: jnp.stack(a), *scans), path, d, odo


@pytest.fixture(scope="module")
def sequence():
    return _sequence(SICK_1CM, 40, 0)


def test_pose_helpers_round_trip():
    rng = np.random.default_rng(1)
    d = rng.normal(0, (0.3, 0.3, 0.5), (20, 3))
    P = compose_poses(d, start=(1.0, -2.0, 0.3))
    np.testing.assert_allclose(relative_poses(P), d, atol=1e-12)
    T = geometry.SE2.from_xy_theta(*[jnp.asarray(v) for v in d.T])
    np.testing.assert_allclose(compose_poses(T), compose_poses(d), atol=1e-6)


def test_pairwise_odometry_chunked(sequence):
    scans, path, d, odo = sequence
    res = pairwise_odometry(scans, init=odo, chunk_size=16)
    assert isinstance(res, RegistrationResult2D) and res.fitness.shape == (39,)
    est = np.asarray(geometry.se2_xytheta(res.T))
    e = est - d
    ok = (np.hypot(e[:, 0], e[:, 1]) <= 0.01) & (np.degrees(np.abs(e[:, 2])) <= 0.2)
    assert ok.mean() >= 0.95
    # chunking is invisible: a single chunk gives the same poses
    res1 = pairwise_odometry(scans, init=odo, chunk_size=64)
    np.testing.assert_allclose(np.asarray(res1.T.parameters()), np.asarray(res.T.parameters()), atol=1e-9)


def _simulated_run(profile, seed, n=41):
    """The foundation simulator: an oval through System 1's two_cubes room (6 × 5 m, the 0.5 m cube
    at laser height inside the loop), ~0.3 m and 9° per scan with a heading wobble, scans ray-cast
    by ``jfusion.sim.simulate_scan`` with the profile's noise and dropped readings, odometry-quality
    guesses."""
    from jfusion import sim

    world = sim.two_cubes()
    t = np.linspace(0.0, 2 * math.pi, n)
    path = np.stack([1.5 + 2.2 * np.cos(t), 1.6 * np.sin(t),
                     np.arctan2(1.6 * np.cos(t), -2.2 * np.sin(t)) + 0.2 * np.sin(3 * t)], -1)
    keys = jax.random.split(jax.random.key(seed), n)
    scans = [sim.simulate_scan(world.scene, world.T_world_laser(geometry.se2(*p)), profile, key=k) for p, k in zip(path, keys)]
    d = relative_poses(path)
    odo = d + np.random.default_rng(seed).normal(0, (0.03, 0.03, math.radians(1.5)), d.shape)
    return jax.tree.map(lambda *a: jnp.stack(a), *scans), d, odo


@pytest.mark.parametrize("profile", [SICK_1CM, URG_04LX], ids=lambda p: p.name)
def test_pairwise_odometry_on_simulated_sequences(profile):
    """Pairs of the foundation simulator's sequences (seeds 0–2, 120 pairs): ≥ 95 % within 1 cm /
    0.2° of the true motion, normalised errors eᵀ Σ⁻¹ e near χ²(3) (URG-04LX with its profile's
    noise model, ``PLICPConfig.for_profile``)."""
    opts = {} if profile is SICK_1CM else {"range_noise": PLICPConfig.for_profile(profile).range_noise}
    E, C, good = [], [], []
    for seed in (0, 1, 2):
        scans, d, odo = _simulated_run(profile, seed)
        res = pairwise_odometry(scans, init=odo, chunk_size=64, **opts)
        truth = geometry.SE2.from_xy_theta(*[jnp.asarray(v) for v in d.T])
        E.append(np.asarray((truth.inverse() @ res.T).log()))
        C.append(np.asarray(res.covariance))
        good.append(np.asarray(res.result) == RESULTS.success)
    e, cov, good = np.concatenate(E), np.concatenate(C), np.concatenate(good)
    ok = (np.hypot(e[:, 0], e[:, 1]) <= 0.01) & (np.degrees(np.abs(e[:, 2])) <= 0.2)
    nees = np.einsum("ni,nij,nj->n", e[good], np.linalg.inv(cov[good]), e[good])
    median, trimmed = np.median(nees), np.mean(nees[nees < np.percentile(nees, 95)])
    # measured: SICK geometry 100 %, NEES median 2.32, trimmed mean 2.51; URG-04LX 97.5 %, 2.95 and
    # 3.34 (5.17 / 5.47 with one σ for all readings). χ²(3): the median of 120 draws lies in
    # 1.74–3.0 (99 %), the mean below the 95th percentile ≈ 2.6; the URG-04LX stays ~1.25×
    # over-confident (heading and x variances ~1.4× too small, y ~1.3× too large)
    assert good.sum() >= 115 and ok.mean() >= 0.95, (good.sum(), ok.mean())
    if profile is SICK_1CM:
        assert 1.74 < median < 3.0 and 1.8 < trimmed < 3.2, (median, trimmed)
    else:
        assert 1.74 < median < 3.3 and 1.8 < trimmed < 3.8, (median, trimmed)


def test_odometry_cli_on_a_simulated_urg_robotlaser_log(tmp_path):
    """`jfusion odometry --sensor urg_04lx` on a ROBOTLASER1 log of 682-beam scans written from the
    foundation simulator, with relations from the true poses: any CARMEN log, not only Intel's."""
    from jfusion._cli import main
    from jfusion.io import CarmenLaser, Relations, write_carmen, write_relations

    scans, d, odo = _simulated_run(URG_04LX, 3)
    truth, odom = compose_poses(d), compose_poses(odo)
    t = 100.0 + 0.1 * np.arange(truth.shape[0])
    recs = [CarmenLaser.from_scan(jax.tree.map(lambda v: v[i], scans), odom_pose=odom[i], ipc_timestamp=t[i], max_range=6.0)
            for i in range(truth.shape[0])]
    write_carmen(tmp_path / "urg.log", recs)
    i, j = np.arange(0, 36), np.arange(5, 41)
    z = relative_poses(truth[i], truth[j])
    zeros = np.zeros_like(z)
    write_relations(tmp_path / "urg.relations", Relations(t[i], t[j], np.c_[z[:, :2], zeros[:, 0]], np.c_[zeros[:, :2], z[:, 2]]))
    out = tmp_path / "out"
    argv = ["odometry", str(tmp_path / "urg.log"), "--relations", str(tmp_path / "urg.relations"), "--sensor", "urg_04lx",
            "--out", str(out), "--quiet"]
    assert main(argv) == 0
    rep = json.loads((out / "report.json").read_text())
    assert rep["message"] == "ROBOTLASER1" and rep["beams"] == 682 and rep["sensor"] == "urg_04lx" and rep["scans"] == 41
    r, o = rep["relations"], rep["odometry_relations"]
    # measured: 0.0054 m / 0.12° over 36 relations 5 scans apart (odometry 0.095 m / 3.0°)
    assert r["count"] == 36 and r["trans_mean_m"] < 0.015 and r["trans_mean_m"] < o["trans_mean_m"] / 4, (r, o)


def test_sequential_beats_pairwise_drift(sequence):
    scans, path, d, odo = sequence
    seq = sequential_odometry(scans, init=odo, keyframe_distance=0.3)
    pw = compose_poses(pairwise_odometry(scans, init=odo, chunk_size=64).T, start=path[0])
    sq = compose_poses(relative_poses(seq.poses), start=path[0])
    chained_odo = compose_poses(odo, start=path[0])
    end = lambda P: np.hypot(*(P[-1, :2] - path[-1, :2]))
    assert len(seq.keyframes) < 20 and seq.matched.all()
    assert end(sq) < 0.03 and end(pw) < 0.05 and end(sq) < end(chained_odo)


def test_sequential_hausdorff_compiles_once(sequence, monkeypatch):
    """Scan to keyframe with the Hausdorff matcher runs one match per scan, all with one compiled
    program (a fresh jit per call recompiled for every scan: 5 s per scan, and on 200 Intel scans
    XLA ran out of memory maps for the generated code)."""
    from jfusion.registration import _hausdorff

    traces = []
    match = _hausdorff.match_hausdorff
    monkeypatch.setattr(_hausdorff, "match_hausdorff", lambda *a, **k: (traces.append(1), match(*a, **k))[1])
    scans, path, d, odo = sequence
    seq = sequential_odometry(jax.tree.map(lambda v: v[:6], scans), init=odo[:5], method="hausdorff")
    assert seq.matched.all() and len(traces) <= 1, len(traces)
    err = relative_poses(seq.poses) - d[:5]
    assert np.max(np.hypot(err[:, 0], err[:, 1])) < 0.05 and np.max(np.abs(err[:, 2])) < math.radians(1.0)


@pytest.mark.parametrize("method", ["pl-icp", pytest.param("hausdorff", marks=pytest.mark.slow)])
def test_match_scans_by_name_same_result_type(method):
    rng = np.random.default_rng(2)
    p1, p2 = np.array([-1.0, -0.5, 0.3]), np.array([-0.9, -0.45, 0.35])
    a = make_scan(SICK_1CM, ROOM, p1, rng, invalid=0.0)
    b = make_scan(SICK_1CM, ROOM, p2, rng, invalid=0.0)
    truth = np.asarray(geometry.se2_xytheta(geometry.se2(*p1).inverse() @ geometry.se2(*p2)))
    tol = {"pl-icp": 0.01, "hausdorff": 0.05}[method]
    res = match_scans(a, b, method=method)
    assert isinstance(res, RegistrationResult2D), method
    est = np.asarray(geometry.se2_xytheta(res.T))
    assert np.hypot(*(est - truth)[:2]) < tol and abs(est[2] - truth[2]) < math.radians(1.0), method
    with pytest.raises(InputError, match="not pl-icp options"):
        match_scans(a, b, method="pl-icp", bogus=1)


def test_odometry_input_errors(sequence):
    scans = sequence[0]
    with pytest.raises(InputError, match="at least 2"):
        pairwise_odometry(jax.tree.map(lambda v: v[:1], scans))
    with pytest.raises(InputError, match="init"):
        sequential_odometry(scans, init=np.zeros((3, 3)))
    with pytest.raises(InputError, match="method"):
        pairwise_odometry(scans, method="ndt")


def _intel(shared_data):
    log = shared_data / "intel" / "intel.clf.bz2"
    rel = shared_data / "intel" / "intel.relations"
    if not log.is_file() or not rel.is_file():
        pytest.skip("Intel log not available")
    return log, rel


def test_intel_smoke_cli_pipeline(shared_data, tmp_path):
    """`jfusion odometry --graph` on the first 300 Intel scans (4 relations): files, report keys,
    and the estimate better than the raw odometry."""
    from jfusion._cli import main

    log, rel = _intel(shared_data)
    out = tmp_path / "out"
    argv = ["odometry", str(log), "--relations", str(rel), "--max-scans", "300", "--graph", "--out", str(out), "--quiet"]
    assert main(argv) == 0
    for name in ("trajectory.txt", "trajectory.png", "map.png", "report.json"):
        assert (out / name).is_file(), name
    rep = json.loads((out / "report.json").read_text())
    assert rep["scans"] == 300 and rep["pairs_per_s"] > 0
    r, o = rep["relations"], rep["odometry_relations"]
    assert set(r) >= {"trans_mean_m", "trans_std_m", "rot_mean_deg", "rot_std_deg"}
    assert r["count"] == 4 and r["trans_mean_m"] < 0.05 and r["trans_mean_m"] < o["trans_mean_m"]
    assert rep["graph"] and rep["keyframes"] > 10 and "matching_relations" in rep
    tum = np.loadtxt(out / "trajectory.txt")
    assert tum.shape == (300, 8)
    np.testing.assert_allclose(np.hypot(tum[:, 6], tum[:, 7]), 1.0, atol=1e-6)


def test_intel_no_relation_in_range_keeps_the_outputs(shared_data, tmp_path):
    """Relations that all fall outside the scans used: a clear error, after the trajectory, the
    figures and the report (without the metric) are written."""
    from jfusion.errors import DegenerateError
    from jfusion.pipelines._odometry import run_odometry

    log, rel = _intel(shared_data)
    with pytest.raises(DegenerateError, match="none of the 2984 relations"):
        run_odometry(log, out=tmp_path, relations=rel, max_scans=20, progress=False)
    rep = json.loads((tmp_path / "report.json").read_text())
    assert rep["scans"] == 20 and "relations" not in rep
    assert np.loadtxt(tmp_path / "trajectory.txt").shape == (20, 8)


@pytest.mark.slow
def test_intel_full_log_relations(shared_data, tmp_path):
    """The whole Intel log (13,631 scans, 2,984 relations), odometry vs matching vs pose graph."""
    from jfusion.pipelines._odometry import run_odometry

    log, rel = _intel(shared_data)
    rep = run_odometry(log, out=tmp_path, relations=rel, graph=True, progress=False)
    odo, match, graph = rep["odometry_relations"], rep["matching_relations"], rep["relations"]
    assert odo["count"] == 2984 and abs(odo["trans_mean_m"] - 7.37) < 0.02
    # measured: matching 1.124 ± 1.601 m (median 0.020: drift on the loop-closing relations),
    # pose graph 0.0231 ± 0.0464 m, 0.253 ± 0.250° (3,252 loop closures)
    assert match["trans_median_m"] < 0.03
    assert match["trans_mean_m"] < odo["trans_mean_m"] / 3
    assert graph["trans_mean_m"] <= 0.03 and graph["rot_mean_deg"] < 0.5
    assert rep["loop_closures"] > 1000


@pytest.mark.slow
def test_intel_full_log_scan_to_map(shared_data, tmp_path):
    """`jfusion odometry --mode map` on the whole Intel log: scan matching alone (no pose graph)."""
    from jfusion._cli import main

    log, rel = _intel(shared_data)
    argv = ["odometry", str(log), "--relations", str(rel), "--mode", "map", "--out", str(tmp_path), "--quiet"]
    assert main(argv) == 0
    rep = json.loads((tmp_path / "report.json").read_text())
    r = rep["relations"]
    # measured: 0.0302 ± 0.0622 m, 0.366 ± 0.566° (scan to keyframe: 1.124 m, 5.75°)
    assert rep["mode"] == "map" and r["count"] == 2984 and rep["revisited_scans"] > 1000
    assert r["trans_mean_m"] <= 0.10 and r["trans_median_m"] < 0.02 and r["rot_mean_deg"] < 1.0


def test_render_scan_reproduces_a_full_circle_scan_and_keeps_the_nearest():
    from jfusion.registration import render_scan

    n = 360
    inc = 2 * math.pi / n
    prof = SensorProfile(name="c360", n_beams=n, angle_min=-math.pi + 0.5 * inc, angle_increment=inc,
                         range_min=0.05, range_max=20.0, noise_abs=0.0)
    rng = np.random.default_rng(5)
    pose = np.array([0.4, -0.7, 0.9])
    scan = make_scan(prof, ROOM, pose, rng, noise=0.0, invalid=0.05)
    pts = np.asarray(scan.points())[np.asarray(scan.valid)]
    c, s = math.cos(pose[2]), math.sin(pose[2])
    world = np.stack([pose[0] + c * pts[:, 0] - s * pts[:, 1], pose[1] + s * pts[:, 0] + c * pts[:, 1]], -1)
    # a farther point behind every one of them must be hidden (z-buffer)
    behind = pose[:2] + 1.5 * (world - pose[:2])
    view = render_scan(np.concatenate([behind, world]), pose, n_beams=n, dtype=jnp.float64)
    np.testing.assert_array_equal(np.asarray(view.valid), np.asarray(scan.valid))
    v = np.asarray(scan.valid)
    np.testing.assert_allclose(np.asarray(view.ranges)[v], np.asarray(scan.ranges)[v], atol=1e-9)
    assert float(view.angle_min) == pytest.approx(prof.angle_min)
    with pytest.raises(InputError, match="n_beams"):
        render_scan(world, pose, n_beams=4)


def test_render_scan_averages_one_surface():
    from jfusion.registration import render_scan

    # three points on the bearing 0 bin: two of one surface (2 cm apart) and one behind it
    pts = np.array([[2.0, 0.0], [2.02, 0.0], [2.6, 0.0]])
    view = render_scan(pts, (0.0, 0.0, 0.0), n_beams=9, depth_tolerance=0.05, dtype=jnp.float64)
    k = int(np.flatnonzero(np.asarray(view.valid))[0])
    assert np.asarray(view.valid).sum() == 1 and float(view.ranges[k]) == pytest.approx(2.01)
    nearest = render_scan(pts, (0.0, 0.0, 0.0), n_beams=9, dtype=jnp.float64)
    assert float(nearest.ranges[k]) == pytest.approx(2.0)
    with pytest.raises(InputError, match="depth_tolerance"):
        render_scan(pts, (0.0, 0.0, 0.0), n_beams=9, depth_tolerance=-1.0)


def _loop(n=60, loops=1.25, seed=0):
    """1¼ laps around the box at (−2, −1) of the room (≈ 25 cm, 7.5° a scan; 3 cm range noise,
    odometry noise 1 cm, 0.5° a step)."""
    rng = np.random.default_rng(seed)
    t = np.linspace(0, 2 * math.pi * loops, n)
    path = np.stack([-0.5 + 2.3 * np.cos(t), -1.0 + 1.5 * np.sin(t), t + math.pi / 2], -1)
    assert all(_free(p) for p in path)
    profile = SensorProfile(**{**SICK_PLS.__dict__, "name": "sick_3cm", "noise_abs": 0.03})
    scans = [make_scan(profile, ROOM, p, rng) for p in path]
    d = relative_poses(path)
    odo = d + rng.normal(0, (0.01, 0.01, math.radians(0.5)), d.shape)
    return jax.tree.map(lambda *a: jnp.stack(a), *scans), path, odo


def test_a_large_revisit_correction_waits_for_the_next_scan_to_agree():
    """A 30 cm wheel-odometry glitch (taken as the pose: the 3 cm gate rejects the scan's
    correction) is removed on the revisit; the large correction is taken one scan later, once the
    next scan's revisit finds the same one (a single scan cannot snap the pose alone)."""
    scans, path, odo = _loop()
    odo = odo.copy()
    odo[39] += (0.3, 0.0, 0.0)
    err, first = {}, {}
    for confirm in (True, False):
        sm = sequential_odometry(scans, init=odo, map_radius=1.0, revisit_age=8, confirm_revisits=confirm)
        P = compose_poses(relative_poses(sm.poses), start=path[0])
        err[confirm] = np.hypot(*(P[:, :2] - path[:, :2]).T)
        first[confirm] = int(np.flatnonzero(sm.revisited)[0])
    # measured: 27-28 cm off from scan 40 on; snapped at 47 alone, at 48 with the confirmation
    assert np.all(err[True][40:first[False]] > 0.2), err[True][38:50]
    assert first[True] == first[False] + 1, first
    assert err[True][first[True]] < 0.01 and err[True][-1] < 0.03, err[True][first[True]:]


def test_scan_to_map_removes_the_drift_on_a_revisit():
    """Scan to map (local map + the map of the first lap) against scan to keyframe on a loop: the
    second lap is matched to the first lap's keyframes, so the end pose drifts less."""
    scans, path, odo = _loop()
    end = lambda seq: np.hypot(*(compose_poses(relative_poses(seq.poses), start=path[0])[-1, :2] - path[-1, :2]))
    kf = sequential_odometry(scans, init=odo)
    sm = sequential_odometry(scans, init=odo, map_radius=1.0, revisit_age=8)
    assert not kf.revisited.any() and sm.matched.mean() > 0.9
    # measured: keyframes 7.9 cm, map 3.0 cm (13 scans of the second lap on the first lap's map)
    assert sm.revisited[-10:].all() and not sm.revisited[:30].any()
    assert end(sm) < 0.04 and end(sm) < 0.5 * end(kf)
    with pytest.raises(InputError, match="map_radius"):
        sequential_odometry(scans, method="hausdorff", map_radius=3.0)
    with pytest.raises(InputError, match="revisit_age"):
        sequential_odometry(scans, map_radius=3.0, revisit_age=0)


def test_odometry_pipeline_option_errors(tmp_path):
    from jfusion.pipelines._odometry import run_odometry

    log = tmp_path / "none.log"  # the options are checked before the log is read
    with pytest.raises(InputError, match="pl-icp"):
        run_odometry(log, out=tmp_path, mode="map", matcher="hausdorff")
    with pytest.raises(InputError, match="graph"):
        run_odometry(log, out=tmp_path, mode="map", graph=True)
    with pytest.raises(InputError, match="map_radius"):
        run_odometry(log, out=tmp_path, mode="pairwise", map_radius=3.0)
    with pytest.raises(InputError, match="sensor"):
        run_odometry(log, out=tmp_path, sensor="lms_291")


def test_odometry_pipeline_sensor_noise_model():
    """``--sensor``: PL-ICP gets the profile's noise model for its covariance, the Hausdorff
    matcher the profile's line thresholds; without it one noise level for every reading."""
    from jfusion.lines import LineParams
    from jfusion.pipelines._odometry import _matcher_options
    from jfusion.scan import URG_04LX

    inc = URG_04LX.angle_increment
    plain = _matcher_options("pl-icp", None, inc, 682, True)
    urg = _matcher_options("pl-icp", "urg_04lx", inc, 682, True)
    assert "range_noise" not in plain and urg == {**plain, "range_noise": (0.01, 0.01, 1.0)}
    assert plain["prior_sigma"] == (0.05, 0.05) and "prior_sigma" not in _matcher_options("pl-icp", None, inc, 682, False)
    assert _matcher_options("hausdorff", None, inc, 682, True) == {}
    assert _matcher_options("hausdorff", "urg_04lx", inc, 682, True) == {"line_params": LineParams.for_profile(URG_04LX)}
