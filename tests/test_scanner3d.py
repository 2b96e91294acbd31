"""System 3 pipeline: voxel downsampling vs NumPy, the organised-grid mesh vs Delaunay, the error
analysis, and end to end against the URG and PTU emulators over TCP loopback and a pty (with fault
injection), through the library and the ``jfusion scan3d`` command."""

import collections
import dataclasses
import json
import math

import numpy as np
import pytest

from jfusion.errors import InputError, ShapeError
from jfusion.kernels import voxel_downsample
from jfusion.pipelines._scanner3d import (
    acquire,
    delaunay_grid_mesh,
    distance_to_scene,
    grid_mesh,
    load_sweep,
    process_sweep,
    repeat_statistics,
    scan3d_report,
    write_scan3d,
)
from jfusion.tilt import TiltMount

# ---------------------------------------------------------------------------------------- voxels


def numpy_voxels(p, v, s, colors=None):
    """Reference: np.unique over ⌊p · (1/s)⌋ (the same correctly rounded product), bincount sums."""
    vox = np.floor(p[v] * p.dtype.type(1.0 / s)).astype(np.int64)
    u, inv, cnt = np.unique(vox, axis=0, return_inverse=True, return_counts=True)
    inv = inv.ravel()
    cent = np.stack([np.bincount(inv, weights=p[v][:, i]) for i in range(3)], axis=1) / cnt[:, None]
    col = None if colors is None else np.stack([np.bincount(inv, weights=colors[v][:, i]) for i in range(colors.shape[1])], 1) / cnt[:, None]
    return u, cent, cnt, col


@pytest.mark.parametrize("dtype", [np.float64, np.float32])
def test_voxels_match_numpy_unique(dtype):
    rng = np.random.default_rng(0)
    M = 20000
    p = (rng.random((M, 3)) * [2.0, 1.5, 1.0] - [1.0, 0.5, 0.2]).astype(dtype)
    p[:, 2] = (0.2 * np.sin(3 * p[:, 0]) + 0.4).astype(dtype)  # points on a surface, as a scan gives
    v = rng.random(M) > 0.1
    c = rng.random((M, 3)).astype(dtype)
    p_bad = p.copy()
    p_bad[~v] = np.nan  # masked points may hold garbage
    u, cent, cnt, col = numpy_voxels(p, v, 0.03, c)
    n = u.shape[0]
    sort = voxel_downsample(p_bad, valid=v, voxel_size=0.03, capacity=n + 50, colors=c)
    grid = voxel_downsample(p_bad, valid=v, voxel_size=0.03, capacity=n + 50, colors=c, method="grid",
                            origin=(-1.0, -0.5, -0.2), grid_shape=(70, 52, 40))
    tol = 1e-12 if dtype == np.float64 else 2e-6
    for r in (sort, grid):
        assert int(r.n_voxels) == n and not bool(r.overflow) and int(r.outside) == 0
        assert np.asarray(r.valid).sum() == n and not np.asarray(r.valid)[n:].any()
        np.testing.assert_array_equal(np.asarray(r.voxels[:n]), u)
        np.testing.assert_array_equal(np.asarray(r.counts[:n]), cnt)
        np.testing.assert_allclose(np.asarray(r.centroids[:n]), cent, atol=tol)
        np.testing.assert_allclose(np.asarray(r.colors[:n]), col, atol=tol)
        assert r.centroids.dtype == dtype


def test_voxel_overflow_and_outside_are_reported():
    rng = np.random.default_rng(1)
    p = rng.random((5000, 3))
    u, cent, cnt, _ = numpy_voxels(p, np.ones(5000, bool), 0.1)
    small = voxel_downsample(p, voxel_size=0.1, capacity=100)
    assert bool(small.overflow) and int(small.n_voxels) == u.shape[0]
    np.testing.assert_allclose(np.asarray(small.centroids), cent[:100], atol=1e-12)  # the first 100, in order
    box = voxel_downsample(p, voxel_size=0.1, capacity=2000, method="grid", origin=(0.0, 0.0, 0.0), grid_shape=(5, 10, 10))
    inside = p[:, 0] < 0.5
    assert int(box.outside) == int((~inside).sum())
    u2, cent2, _, _ = numpy_voxels(p, inside, 0.1)
    np.testing.assert_allclose(np.asarray(box.centroids[: u2.shape[0]]), cent2, atol=1e-12)
    huge = voxel_downsample(np.array([[0.0, 0, 0], [1e7, 1e7, 1e7]]), voxel_size=1e-5, capacity=4)
    assert bool(huge.overflow)  # the key space does not fit: said, not silently wrong
    with pytest.raises(InputError, match="grid"):
        voxel_downsample(p, voxel_size=0.1, capacity=10, method="grid")
    with pytest.raises(ShapeError, match="points"):
        voxel_downsample(p[:, :2], voxel_size=0.1, capacity=10)


# ------------------------------------------------------------------------------------------ mesh


def _grid_points(T, N, *, depth=None):
    th = np.linspace(-0.6, 0.6, N)
    ph = np.linspace(-0.3, 0.3, T)
    r = np.full((T, N), 2.0) if depth is None else depth
    from jfusion.tilt import tilt_points

    return np.asarray(tilt_points(r, th[None, :], ph[:, None], mount=TiltMount())), r


def test_organised_mesh_topology_orientation_and_delaunay():
    import trimesh

    T, N = 12, 17
    pts, r = _grid_points(T, N)
    v = np.ones((T, N), bool)
    faces = grid_mesh(pts, v, ranges=r, max_edge=1.0).compact()
    assert faces.shape == (2 * (T - 1) * (N - 1), 3)
    m = trimesh.Trimesh(pts.reshape(-1, 3), faces, process=False)
    # a disc: every interior edge shared by two triangles, Euler characteristic 1, consistent winding
    edges = collections.Counter(map(tuple, np.sort(m.edges, axis=1)))
    assert set(edges.values()) == {1, 2}
    assert sum(1 for c in edges.values() if c == 1) == 2 * (T - 1) + 2 * (N - 1)
    assert len(m.vertices) - len(edges) + len(faces) == 1
    assert m.is_winding_consistent
    # counter-clockwise seen from the sensor (at the origin)
    centres = m.triangles_center
    assert np.all(np.sum(m.face_normals * -centres, axis=1) > 0)
    # the same count as a 2.5D Delaunay triangulation of the full grid
    assert delaunay_grid_mesh(v).shape[0] == faces.shape[0]
    # with an interior hole the mesh is an annulus: Euler characteristic 0, two boundary loops
    vh = v.copy()
    vh[4:7, 6:10] = False
    fh = grid_mesh(pts, vh, ranges=r, max_edge=1.0).compact()
    eh = collections.Counter(map(tuple, np.sort(np.concatenate([fh[:, [0, 1]], fh[:, [1, 2]], fh[:, [2, 0]]]), axis=1)))
    assert set(eh.values()) == {1, 2}
    assert np.unique(fh).size - len(eh) + len(fh) == 0
    boundary = [e for e, c in eh.items() if c == 1]
    hole_rim = [e for e in boundary if all(0 < k // N < T - 1 and 0 < k % N < N - 1 for k in e)]
    deg = collections.Counter(k for e in hole_rim for k in e)
    assert hole_rim and set(deg.values()) == {2} and len(deg) == len(hole_rim)  # one closed loop
    assert all(vh.ravel()[k] for k in deg)


def test_organised_mesh_skips_holes_and_depth_jumps_that_delaunay_bridges():
    T, N = 10, 14
    depth = np.where(np.arange(N)[None, :] < 7, 1.5, 3.0) * np.ones((T, 1))
    pts, r = _grid_points(T, N, depth=depth)
    v = np.ones((T, N), bool)
    v[4:6, 2:4] = False
    f = grid_mesh(pts, v, ranges=r, max_edge=0.02, max_edge_per_m=0.05).compact()
    used = np.unique(f)
    assert not np.isin(np.flatnonzero(~v.ravel()), used).any()
    # no triangle spans the 1.5 m → 3 m jump
    cols = f % N
    assert not np.any((cols.min(axis=1) < 7) & (cols.max(axis=1) >= 7))
    # Delaunay triangulates across the hole and the jump
    d = delaunay_grid_mesh(v)
    dc = d % N
    assert np.any((dc.min(axis=1) < 7) & (dc.max(axis=1) >= 7)) and d.shape[0] > f.shape[0]
    with pytest.raises(InputError, match="2×2"):
        grid_mesh(pts[:1], v[:1])


# ---------------------------------------------------------------------------------- error analysis


def test_repeat_statistics_formulas_and_the_seed_figures():
    rng = np.random.default_rng(5)
    x = rng.normal(1.90869, 0.002736, (100, 3))
    v = np.ones_like(x, bool)
    v[::7, 2] = False
    st = repeat_statistics(x, v)
    np.testing.assert_allclose(st.std_mm[:2], np.std(x[:, :2] * 1000, axis=0, ddof=0), rtol=1e-12)
    np.testing.assert_allclose(st.std_mm[2], np.std(x[v[:, 2], 2] * 1000, ddof=0), rtol=1e-12)
    np.testing.assert_allclose(st.sem_mm, st.std_mm / np.sqrt(st.count), rtol=1e-12)
    assert st.count.tolist() == [100, 100, 100 - len(range(0, 100, 7))]
    # the seed: n = 100 readings, s = 2.736 mm gives s/√n = 0.2736 mm (printed 0.274)
    exact = (x - x.mean(0)) / x.std(0) * 0.002736 + 1.90869
    st2 = repeat_statistics(exact, np.ones_like(x, bool))
    np.testing.assert_allclose(st2.std_single_mm, 2.736, rtol=1e-9)
    np.testing.assert_allclose(st2.std_mean_mm, 0.2736, rtol=1e-9)
    np.testing.assert_allclose(st2.mean_mm, 1908.69, rtol=1e-12)


def test_distance_to_scene_matches_brute_force():
    from jfusion.sim import table_scene

    scene = table_scene().scene
    rng = np.random.default_rng(2)
    p = rng.uniform([-0.5, -1.5, -0.2], [3.0, 1.5, 2.0], (300, 3))
    got = np.asarray(distance_to_scene(p, scene))
    c, u, w, h = (np.asarray(a) for a in (scene.center, scene.axis_u, scene.axis_v, scene.half_extent))
    ref = np.empty(300)
    for i in range(300):
        best = np.inf
        for k in range(c.shape[0]):
            a = np.clip((p[i] - c[k]) @ u[k], -h[k, 0], h[k, 0])
            b = np.clip((p[i] - c[k]) @ w[k], -h[k, 1], h[k, 1])
            best = min(best, np.linalg.norm(p[i] - c[k] - a * u[k] - b * w[k]))
        ref[i] = best
    np.testing.assert_allclose(got, ref, atol=1e-12)


# ------------------------------------------------------------------------------------ end to end


@pytest.fixture(scope="module")
def world():
    from jfusion.sim import table_scene

    return table_scene()


def _emulators(world, *, faults=None, realtime=False, seed=1):
    """A URG and a PTU emulator on one fresh clock (fast mode: virtual, pushed by the URG)."""
    from jfusion.sim._device_server import EmulatorClock
    from jfusion.sim._ptu_emulator import PtuEmulator
    from jfusion.sim._urg_emulator import SceneRangeSource, UrgEmulator

    clock = EmulatorClock()
    ptu = PtuEmulator(accel=20000.0, clock=clock)
    src = SceneRangeSource(world.scene, lambda t: world.T_world_laser(ptu.tilt_rad(t)), world.profile, seed=seed)
    src(0.0)  # compile the ray cast before the driver's timeouts start counting
    # speedup: the host polls the PTU between scans; a clock jumping during a poll spoils it
    return UrgEmulator(src, realtime=realtime, faults=faults, clock=clock, speedup=20.0), ptu


def _scan(world, transport, *, mode, tilts, faults=None, repeats=5, clock="sensor", seed=1, beam_time_step=None):
    from jfusion.io._ptu import PtuD46
    from jfusion.io._scip import ScipSensor

    urg, ptu_emu = _emulators(world, faults=faults, seed=seed)
    with urg.serve(transport) as su, ptu_emu.serve(transport) as sp:
        # the host reads the emulators' (virtual) clock, as a host reads real time against real devices
        with ScipSensor(su.url, clock=urg.clock) as lrf, PtuD46(sp.url) as ptu:
            sweep = acquire(lrf, ptu, tilts, mode=mode, mount=TiltMount(world.mount_offset), settle=0.0,
                            repeats=repeats, clock=clock, beam_time_step=beam_time_step, timer=urg.clock)
            stats = lrf.stats
    return sweep, urg, stats, ptu_emu


def _check_delivered_are_sent(sweep, urg):
    """Every value in the recording is exactly what the emulator sent in a clean frame."""
    sent = {e.sensor_ms: e.values for e in urg.log if e.fate == "sent"}
    for ms, raw in zip(sweep.sensor_time_ms, sweep.raw):
        np.testing.assert_array_equal(sent[int(ms)], raw)


def _report(world, sweep):
    res = process_sweep(sweep, repeat_timing=False)
    return res, scan3d_report(sweep, res, truth=world.scene, T_world_base=world.T_world_tilt)


def test_stop_scan_over_tcp(world, tmp_path):
    sweep, urg, stats, _ = _scan(world, "tcp", mode="stop", tilts=np.arange(0.0, 24.01, 2.0))
    assert sweep.n_scans == 13 and sweep.lost_scans == 0 and sweep.requested_scans == 18
    np.testing.assert_allclose(np.degrees(sweep.tilt[:, 0]), np.arange(0.0, 24.01, 2.0), atol=0.03)
    _check_delivered_are_sent(sweep, urg)
    res, rep = _report(world, sweep)
    assert rep["truth"]["median_error_m"] <= 0.015
    assert rep["holes"] == int((~np.asarray(res.filled.valid)).sum()) and rep["lost_scans"] == 0
    assert 0 < rep["std_mean_mm"] < rep["std_single_mm"] < 40.0
    paths = write_scan3d(tmp_path, sweep, res, rep)
    back = load_sweep(paths["raw"])
    np.testing.assert_array_equal(back.raw, sweep.raw)
    np.testing.assert_array_equal(back.tilt, sweep.tilt)
    from jfusion.io import read_carmen, read_cloud, read_mesh

    log = read_carmen(paths["carmen"])
    lasers = list(log.lasers())
    assert len(lasers) == 13
    np.testing.assert_allclose([float(x) for x in log.params["jfusion_tilt_rad"].split(",")], sweep.tilt.mean(1))
    np.testing.assert_allclose(lasers[3].ranges[sweep.valid[3]], sweep.ranges[3][sweep.valid[3]])
    assert len(read_cloud(paths["cloud"])) == rep["voxels"]
    assert read_mesh(paths["mesh"]).faces.shape[0] == rep["faces"]
    assert json.loads(paths["report"].read_text())["points"] == rep["points"]


def test_sweep_ends_are_dated_from_the_speed_when_polls_around_them_were_rejected():
    """Polls every 0.1 s of a unit resting at 0, moving at 20°/s from t = 0.23 s and resting at 10°
    from t = 0.73 s, with the polls around both ends rejected: the departure and arrival are put
    back, and the interpolated tilt is exact (plain interpolation is off by up to 1.4°)."""
    from jfusion.pipelines._scanner3d import _with_ends

    v = math.radians(20.0)

    def truth(t):
        return np.clip((t - 0.23) * v, 0.0, math.radians(10.0))

    ts = np.array([0.0, 0.1, 0.4, 0.5, 0.6, 0.9, 1.0])  # 0.2, 0.3 and 0.7, 0.8 rejected
    ph = truth(ts)
    t2, p2 = _with_ends(ts, ph, math.radians(19.0), 1e-6)
    np.testing.assert_allclose(t2, [0.0, 0.1, 0.23, 0.4, 0.5, 0.6, 0.73, 0.9, 1.0], atol=1e-12)
    t = np.linspace(0.0, 1.0, 1001)
    plain = np.degrees(np.max(np.abs(np.interp(t, ts, ph) - truth(t))))
    fixed = np.degrees(np.max(np.abs(np.interp(t, t2, p2) - truth(t))))
    assert plain > 1.0 and fixed < 1e-9, (plain, fixed)
    # nothing to add when the polls bracket both ends, or when the unit never moved
    tight = np.array([0.0, 0.2, 0.23, 0.4, 0.73, 0.8])
    assert _with_ends(tight, truth(tight), v, 1e-6)[0].size == tight.size
    assert _with_ends(ts, np.zeros_like(ts), v, 1e-6)[0].size == ts.size


def test_fast_sweep_per_beam_timing_matches_stop_scan(world):
    """Noise-free table scene: a fast-mode continuous sweep over a pty (2° per scan, so the tilt
    turns 1.3° during one scan; the emulators and the host on one virtual clock) gives a cloud as
    good as stop-scan when each beam gets its own time, and a clearly worse one when the scan is
    treated as one instant. (Noisy sweeps: the fault tests below.)"""
    tilts = np.arange(0.0, 24.01, 2.0)
    errs = {}
    for name, mode, transport in (("stop", "stop", "tcp"), ("sweep", "sweep", "pty")):
        sweep, urg, _, ptu = _scan(world, transport, mode=mode, tilts=tilts, repeats=0, seed=None)
        if name == "sweep":
            assert sweep.mode == "sweep" and sweep.n_scans >= 11 and sweep.lost_scans == 0
            assert np.all(np.diff(sweep.tilt.mean(1)) > 0)
            assert urg.clock.skew > 0.5  # the sweep did run on virtual time, ahead of the real clock
            _check_delivered_are_sent(sweep, urg)
            # every beam's recorded tilt equals the emulated head's tilt at that beam's time
            start = {e.sensor_ms: e.t for e in urg.log}
            truth = np.stack([ptu.tilt_rad(urg.beam_times(start[int(ms) % (1 << 24)])) for ms in sweep.sensor_time_ms])
            # a poll is accepted when its round trip is under a quarter period (25 ms) and is dated
            # within it, so at 20°/s a beam's tilt is guaranteed to 0.5°; on a quiet host the
            # round trips are short and the error stays near 0.035°, under load it grows towards
            # the bound (0.28° seen at load 10 on 2 cores). Beams between two accepted polls are
            # interpolated; the departure and arrival of the unit come from its speed (without
            # them, rejected polls at the end of the sweep put a scan's worth of beams up to 0.95°
            # off under load): the bound holds for 99 % of the beams, twice the bound for all
            tilt_err = np.abs(sweep.tilt - truth)
            bound = np.radians(2.0) * 10 * 0.025
            assert np.percentile(tilt_err, 99) < bound and np.max(tilt_err) < 2 * bound, np.sort(tilt_err.ravel())[-5:]
            assert np.median(tilt_err) < np.radians(0.05)
            assert np.ptp(sweep.tilt[5]) > np.radians(1.0)  # the tilt did change within a scan
            # the same recording with each scan taken as one instant (beam_time_step=0): every beam
            # gets the tilt at the scan's timestamp
            instant = dataclasses.replace(sweep, tilt=np.repeat(sweep.tilt[:, :1], sweep.tilt.shape[1], axis=1))
            errs["instant"] = _report(world, instant)[1]["truth"]["median_error_m"]
        errs[name] = _report(world, sweep)[1]["truth"]["median_error_m"]
    assert errs["stop"] < 0.0005 and errs["sweep"] < 0.001
    assert errs["instant"] > 3 * errs["sweep"] and errs["instant"] > 0.002


@pytest.mark.parametrize("mode, transport", [("stop", "tcp"), ("sweep", "pty")])
def test_faults_every_scan_delivered_or_counted(world, mode, transport):
    sweep, urg, stats, _ = _scan(world, transport, mode=mode, tilts=np.arange(0.0, 24.01, 2.0),
                              faults="corrupt=0.15,disconnect_after=9,seed=4")
    fates = collections.Counter(e.fate for e in urg.log)
    assert fates["corrupted"] >= 1 and fates["disconnected"] == 1  # the faults did happen
    assert stats.reconnects >= 1
    if mode == "stop":
        # every tilt and every repeat is a slot: a scan or a lost scan (GD replies are retried)
        assert sweep.n_scans + sweep.repeat_ranges.shape[0] + sweep.lost_scans == sweep.requested_scans == 18
    else:
        # the driver's own books: every streamed slot delivered or lost
        assert stats.delivered + stats.lost == sweep.requested_scans
        assert sweep.lost_scans == stats.lost
    _check_delivered_are_sent(sweep, urg)  # no corrupt value reached the recording
    _, rep = _report(world, sweep)
    assert rep["truth"]["median_error_m"] <= 0.015


def test_cli_scan3d_and_replay(world, tmp_path):
    from jfusion._cli import main

    urg, ptu = _emulators(world)
    with urg.serve("tcp") as su, ptu.serve("tcp") as sp:
        rc = main(["scan3d", "--lrf", su.url, "--ptu", sp.url, "--tilt=0:20:4", "--out", str(tmp_path / "a"),
                   "--truth", "table_scene", "--settle", "0", "--repeats", "3", "--quiet", "--mesh-format", "glb"])
    assert rc == 0
    rep = json.loads((tmp_path / "a" / "report.json").read_text())
    for key in ("points", "points_per_s", "invalid_fraction", "lost_scans", "std_single_mm", "std_mean_mm"):
        assert key in rep
    assert rep["scans"] == 6 and rep["truth"]["median_error_m"] <= 0.015
    assert (tmp_path / "a" / "mesh.glb").is_file() and (tmp_path / "a" / "cloud.ply").is_file()
    rc = main(["scan3d", "--replay", str(tmp_path / "a" / "raw.npz"), "--out", str(tmp_path / "b"), "--voxel", "0.05",
               "--truth", "table_scene"])
    assert rc == 0
    rep2 = json.loads((tmp_path / "b" / "report.json").read_text())
    assert rep2["points"] == rep["points"] and rep2["voxels"] < rep["voxels"]
    assert rep2["truth"]["median_error_m"] == pytest.approx(rep["truth"]["median_error_m"])
    # clean errors
    assert main(["scan3d", "--out", str(tmp_path / "c")]) == 1
    assert main(["scan3d", "--replay", str(tmp_path / "a" / "raw.npz"), "--out", str(tmp_path / "c"), "--truth", "moon"]) == 1
    with pytest.raises(InputError, match="--tilt"):
        from jfusion._cli._scan3d import parse_tilts

        parse_tilts("5:1:1")


@pytest.mark.slow
def test_full_sweep_with_urg_faults(world):
    """The whole table scene at 0.5° (49 scans), 1 % corrupt frames and a disconnect mid-sweep."""
    for mode, transport in (("stop", "tcp"), ("sweep", "pty")):
        sweep, urg, stats, _ = _scan(world, transport, mode=mode, tilts=np.arange(0.0, 24.01, 0.5),
                                  faults="corrupt=0.01,disconnect_after=30,seed=2", repeats=20)
        assert sweep.n_scans >= 45
        _check_delivered_are_sent(sweep, urg)
        res, rep = _report(world, sweep)
        assert rep["truth"]["median_error_m"] <= 0.015
        assert rep["filled"] > 100 and rep["truth"]["filled_median_error_m"] <= 0.02
        if mode == "sweep":
            assert stats.delivered + stats.lost == sweep.requested_scans


def test_process_sweep_rejects_too_few_scans(world):
    from jfusion.pipelines._scanner3d import Sweep

    one = Sweep(ranges=np.ones((1, 5)), valid=np.ones((1, 5), bool), raw=np.ones((1, 5), np.int64), tilt=np.zeros((1, 5)),
                angles=np.linspace(-1, 1, 5), time=np.zeros(1), sensor_time_ms=np.zeros(1, np.int64), counter=np.zeros(1, np.int64),
                mode="stop", lost_scans=0, requested_scans=1, repeat_ranges=np.zeros((0, 5)), repeat_valid=np.zeros((0, 5), bool),
                mount_offset=np.zeros(3))
    with pytest.raises(InputError, match="at least 2"):
        process_sweep(one)
