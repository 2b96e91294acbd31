"""CARMEN logs, the Kümmerle relations metric and `jfusion info`, against the real Intel log."""

import bz2
import gzip
import json
import math
import pathlib
import shutil
import subprocess
import sys
import time

import jax.numpy as jnp
import jaxlie
import numpy as np
import pytest

import jfusion
from jfusion.errors import DegenerateError, FormatError, InputError
from jfusion.io import (
    CarmenLaser,
    CarmenOdometry,
    Relations,
    describe,
    flaser_geometry,
    format_info,
    read_carmen,
    read_relations,
    relations_metric,
    stack_scans,
    write_carmen,
    write_relations,
)
from jfusion.io import _carmen

INTEL_SCANS = 13631
INTEL_ODOM = 26915


@pytest.fixture(scope="module")
def intel(shared_data):
    path = shared_data / "intel" / "intel.clf.bz2"
    log = read_carmen(path)
    # process CPU time, not wall time: the other test workers share the cores
    t0 = time.process_time()
    records = list(log)
    elapsed = time.process_time() - t0
    return {"path": path, "log": log, "records": records, "elapsed": elapsed}


@pytest.fixture(scope="module")
def intel_odometry(intel):
    lasers = [r for r in intel["records"] if isinstance(r, CarmenLaser)]
    stamps = np.array([r.ipc_timestamp for r in lasers])
    poses = np.stack([r.odom_pose for r in lasers])
    return stamps, poses


# ------------------------------------------------------------------------------------ reading


def test_intel_counts_and_first_records(intel):
    log, recs = intel["log"], intel["records"]
    lasers = [r for r in recs if isinstance(r, CarmenLaser)]
    odo = [r for r in recs if isinstance(r, CarmenOdometry)]
    assert len(lasers) == INTEL_SCANS and len(odo) == INTEL_ODOM
    assert log.counts == {"FLASER": INTEL_SCANS, "ODOM": INTEL_ODOM, "PARAM": 2}
    assert log.skipped_messages == {"PARAM": 2}
    assert log.params == {"robot_frontlaser_offset": "0.0", "robot_rearlaser_offset": "0.0"}
    assert log.bad_lines == []
    # the log's first line (SOURCE.md): ODOM 0 0 -0.002458 ... 976052857.337284 nohost 0.000000
    o = odo[0]
    np.testing.assert_array_equal(o.pose, [0.0, 0.0, -0.002458])
    assert o.ipc_timestamp == 976052857.337284 and o.hostname == "nohost" and o.logger_timestamp == 0.0
    s = lasers[0]
    assert s.message == "FLASER" and s.n_beams == 180
    assert s.ipc_timestamp == 976052857.337530 and s.logger_timestamp == 0.000246
    # this log's laser pose is the raw odometry
    np.testing.assert_array_equal(s.laser_pose, s.odom_pose)
    assert s.line > 0 and recs[0].line < s.line


def test_intel_ranges_and_no_return_mask(intel):
    lasers = [r for r in intel["records"] if isinstance(r, CarmenLaser)]
    allr = np.concatenate([r.ranges for r in lasers])
    valid = np.concatenate([r.valid for r in lasers])
    # SOURCE.md: ranges 0.20–26.37 m plus the no-return value 81.83 m
    assert set(np.unique(allr[~valid])) == {81.83}
    assert allr[valid].min() == pytest.approx(0.20) and allr[valid].max() == pytest.approx(26.37)
    scan = lasers[0].scan
    assert isinstance(scan, jfusion.LaserScan)
    np.testing.assert_array_equal(np.asarray(scan.valid), lasers[0].valid)
    np.testing.assert_allclose(np.asarray(scan.ranges)[lasers[0].valid], lasers[0].ranges[lasers[0].valid])
    assert np.all(np.asarray(scan.ranges)[~lasers[0].valid] == 0)
    ang = np.degrees(np.asarray(scan.angles()))
    np.testing.assert_allclose(ang[[0, 90, 179]], [-90.0, 0.0, 89.0], atol=1e-9)


def test_intel_parse_speed(intel):
    lines = intel["log"].lines
    rate = lines / intel["elapsed"]
    print(f"intel.clf.bz2: {lines} lines in {intel['elapsed']:.2f} s = {rate:,.0f} lines/s")
    assert rate > 3000  # measured ~30,000 lines/s on an idle 2-core machine


def test_reader_streams(shared_data, monkeypatch):
    """The first record arrives after reading only its own line, not the whole 16 MB log."""
    consumed = []

    class Counting:
        def __init__(self, fh):
            self.fh = fh

        def __enter__(self):
            return self

        def __exit__(self, *exc):
            self.fh.close()

        def __iter__(self):
            for line in self.fh:
                consumed.append(len(line))
                yield line

    real = _carmen.open_text
    monkeypatch.setattr(_carmen, "open_text", lambda p: Counting(real(p)))
    it = iter(read_carmen(shared_data / "intel" / "intel.clf.bz2"))
    next(r for r in it if isinstance(r, CarmenLaser))
    assert sum(consumed) < 20_000


def test_flaser_geometry_convention():
    for n, step in ((180, 1.0), (181, 1.0), (360, 0.5), (361, 0.5)):
        a0, da = flaser_geometry(n)
        assert math.degrees(a0) == pytest.approx(-90.0) and math.degrees(da) == pytest.approx(step)
    with pytest.raises(InputError):
        flaser_geometry(1)


def test_stack_scans(intel):
    lasers = [r for r in intel["records"] if isinstance(r, CarmenLaser)][:50]
    scans, times = stack_scans(lasers)
    assert scans.ranges.shape == (50, 180) and times.dtype == np.float64
    np.testing.assert_array_equal(times, [r.ipc_timestamp for r in lasers])
    for k in (0, 17, 49):
        np.testing.assert_array_equal(np.asarray(scans.valid[k]), np.asarray(lasers[k].scan.valid))
        np.testing.assert_allclose(np.asarray(scans.points()[k]), np.asarray(lasers[k].scan.points()))
    other = CarmenLaser.from_scan(jfusion.LaserScan.from_ranges(np.ones(10), angle_min=-1.0, angle_increment=0.2))
    with pytest.raises(InputError, match="beam counts"):
        stack_scans([lasers[0], other])


# ------------------------------------------------------------------------------------ writing


def _same(a, b):
    assert type(a) is type(b)
    if isinstance(a, CarmenLaser):
        assert a.message == b.message
        np.testing.assert_array_equal(a.ranges, b.ranges)
        np.testing.assert_array_equal(a.remissions, b.remissions)
        assert (a.angle_min, a.angle_increment, a.max_range) == (b.angle_min, b.angle_increment, b.max_range)
        for x, y in ((a.laser_pose, b.laser_pose), (a.odom_pose, b.odom_pose)):
            assert (x is None) == (y is None)
            if x is not None:
                np.testing.assert_array_equal(x, y)
        assert a.config == b.config and a.motion == b.motion
    else:
        np.testing.assert_array_equal(a.pose, b.pose)
        assert (a.tv, a.rv, a.accel) == (b.tv, b.rv, b.accel)
    assert (a.ipc_timestamp, a.hostname, a.logger_timestamp) == (b.ipc_timestamp, b.hostname, b.logger_timestamp)


@pytest.mark.parametrize("suffix", [".clf", ".clf.gz", ".clf.bz2"])
def test_round_trip_intel_excerpt(intel, tmp_path, suffix):
    recs = intel["records"][:300]
    out = tmp_path / f"excerpt{suffix}"
    assert write_carmen(out, recs, params=intel["log"].params) == 300
    log = read_carmen(out)
    back = list(log)
    assert len(back) == 300
    for a, b in zip(recs, back):
        _same(a, b)
    assert log.params == intel["log"].params
    # compression is recognised by its magic bytes, not by the name
    renamed = tmp_path / "no_suffix.log"
    shutil.copy(out, renamed)
    assert len(list(read_carmen(renamed))) == 300


def test_robotlaser_round_trip_with_remissions_and_raw(tmp_path):
    rng = np.random.default_rng(0)
    r = rng.uniform(0.1, 5.0, 11)
    r[3] = 5.6  # at max range: no return
    rec = CarmenLaser(
        message="ROBOTLASER1", ranges=r, angle_min=-1.2, angle_increment=0.24, max_range=5.6,
        laser_pose=np.array([1.0, 2.0, 0.3]), odom_pose=np.array([0.9, 2.1, 0.31]), ipc_timestamp=1234.5678901234,
        hostname="robot", logger_timestamp=1.25, remissions=rng.uniform(0, 1, 11),
        config=_carmen.LaserConfig(laser_type=2, fov=2.4, accuracy=0.01, remission_mode=1),
        motion=(0.1, -0.02, 0.5, 0.2, 0.0),
    )
    raw = CarmenLaser(
        message="RAWLASER2", ranges=r, angle_min=-1.2, angle_increment=0.24, max_range=5.6, laser_pose=None,
        odom_pose=None, ipc_timestamp=1234.6, config=_carmen.LaserConfig(laser_type=2, fov=2.4, accuracy=0.01, remission_mode=0),
    )
    write_carmen(tmp_path / "rl.log", [rec, raw])
    a, b = list(read_carmen(tmp_path / "rl.log"))
    _same(rec, a)
    _same(raw, b)
    assert not a.valid[3] and a.valid.sum() == 10
    np.testing.assert_allclose(np.asarray(a.scan.angles())[[0, 10]], [-1.2, -1.2 + 2.4])


def test_robotlaser_documented_layout_without_remission_block(tmp_path):
    """The CARMEN documentation's ROBOTLASER1 has neither the remission count nor turn_axis."""
    line = ("ROBOTLASER1 0 -1.570796 3.141593 0.017453 81.9 0.01 0 3 1.0 2.0 81.9 "
            "0.5 0.6 0.1 0.4 0.6 0.1 0.0 0.0 0.0 0.0 100.5 host 0.5\n")
    (tmp_path / "doc.log").write_text(line)
    (rec,) = list(read_carmen(tmp_path / "doc.log"))
    np.testing.assert_array_equal(rec.ranges, [1.0, 2.0, 81.9])
    np.testing.assert_array_equal(rec.valid, [True, True, False])
    np.testing.assert_array_equal(rec.laser_pose, [0.5, 0.6, 0.1])
    np.testing.assert_array_equal(rec.odom_pose, [0.4, 0.6, 0.1])
    assert rec.remissions.size == 0 and rec.motion == (0.0, 0.0, 0.0, 0.0) and rec.ipc_timestamp == 100.5


def test_from_scan_round_trip(tmp_path):
    ranges = np.linspace(0.5, 5.0, 682)
    ranges[5] = 0.0  # an error code: invalid
    scan = jfusion.scan.URG_04LX.scan(ranges, timestamp=10.0)
    rec = CarmenLaser.from_scan(scan, odom_pose=(1.0, 2.0, 0.5), ipc_timestamp=1.7e9 + 0.123456, max_range=5.6)
    write_carmen(tmp_path / "s.log", [rec])
    (back,) = list(read_carmen(tmp_path / "s.log"))
    np.testing.assert_array_equal(np.asarray(back.scan.valid), np.asarray(scan.valid))
    np.testing.assert_allclose(np.asarray(back.scan.ranges), np.asarray(scan.ranges))
    np.testing.assert_allclose(np.asarray(back.scan.angles()), np.asarray(scan.angles()), atol=1e-12)
    assert back.ipc_timestamp == 1.7e9 + 0.123456
    with pytest.raises(InputError, match="max_range"):
        CarmenLaser.from_scan(scan, max_range=4.0)


def test_writer_is_atomic(intel, tmp_path):
    out = tmp_path / "log.clf"
    write_carmen(out, intel["records"][:5])
    before = out.read_bytes()

    def failing():
        yield from intel["records"][:100]
        raise RuntimeError("crash half-way")

    with pytest.raises(RuntimeError):
        write_carmen(out, failing())
    assert out.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["log.clf"]
    with pytest.raises(InputError, match="non-finite"):
        write_carmen(tmp_path / "nan.clf", [CarmenOdometry(pose=np.array([np.nan, 0, 0]), tv=0, rv=0, accel=0, ipc_timestamp=1.0)])


# ------------------------------------------------------------------------------------ bad input

GOOD_ODOM = "ODOM 0.0 0.0 0.0 0.0 0.0 0.0 10.0 host 0.0\n"
GOOD_FLASER = "FLASER 3 1.0 2.0 3.0 0 0 0 0 0 0 11.0 host 1.0\n"


@pytest.mark.parametrize(
    "bad, match",
    [
        ("FLASER 3 1.0 2.0 3.0 0 0 0 0 0 0 11.0 host\n", "expected 14 fields"),  # truncated line
        ("FLASER 3 1.0 2.0 0 0 0 0 0 0 11.0 host 1.0\n", "expected 14 fields"),  # wrong count
        ("FLASER 3 1.0 nan 3.0 0 0 0 0 0 0 11.0 host 1.0\n", "non-finite"),
        ("FLASER 3 1.0 abc 3.0 0 0 0 0 0 0 11.0 host 1.0\n", "'abc' is not a number"),
        ("FLASER 3 1.0 -2.0 3.0 0 0 0 0 0 0 11.0 host 1.0\n", "negative"),
        ("FLASER x 1.0 2.0 3.0 0 0 0 0 0 0 11.0 host 1.0\n", "num_readings"),
        ("ODOM 0.0 0.0 0.0 0.0 0.0 10.0 host 0.0\n", "expected 10 fields"),
        ("ROBOTLASER1 0 -1.5 3.1 0.01 80 0.01 0 5 1 2 3\n", "expected 5 readings"),
        ("3.14 garbage\n", "not a CARMEN message name"),
    ],
)
def test_bad_lines_raise_with_file_and_line(tmp_path, bad, match):
    path = tmp_path / "bad.log"
    path.write_text("# header\n" + GOOD_ODOM + bad + GOOD_FLASER)
    got = []
    with pytest.raises(FormatError, match=match) as exc:
        for rec in read_carmen(path):
            got.append(rec)
    assert exc.value.line == 3 and exc.value.path == str(path)
    assert f"{path}:3:" in str(exc.value)
    assert len(got) == 1 and isinstance(got[0], CarmenOdometry)  # the record before is not lost


def test_non_strict_skips_and_reports(tmp_path):
    path = tmp_path / "mixed.log"
    path.write_text(GOOD_ODOM + "FLASER 3 1.0 nan 3.0 0 0 0 0 0 0 11.0 host 1.0\n" + "SYNC tag 12 host 2\n" + "FOO 1 2\n" + GOOD_FLASER + "ODOM 1 2\n")
    log = read_carmen(path, strict=False)
    recs = list(log)
    assert [type(r).__name__ for r in recs] == ["CarmenOdometry", "CarmenLaser"]
    assert [b.line for b in log.bad_lines] == [2, 6]
    assert "non-finite" in log.bad_lines[0].message
    assert log.skipped_messages == {"SYNC": 1, "FOO": 1}
    log = read_carmen(path, strict=False, unknown="raise")
    list(log)
    assert [b.line for b in log.bad_lines] == [2, 4, 6] and "unknown message type 'FOO'" in log.bad_lines[1].message
    path.write_text(GOOD_ODOM + "SYNC tag 12 host 2\n" + "FOO 1 2\n")
    with pytest.raises(FormatError, match="unknown message type 'FOO'") as exc:
        list(read_carmen(path, unknown="raise"))
    assert exc.value.line == 3


def test_truncated_compressed_stream(intel, tmp_path):
    full = tmp_path / "full.clf.gz"
    write_carmen(full, intel["records"][:2000])
    data = full.read_bytes()
    cut = tmp_path / "cut.clf.gz"
    cut.write_bytes(data[: len(data) // 2])
    got = []
    with pytest.raises(FormatError, match="truncated or corrupt"):
        for r in read_carmen(cut):
            got.append(r)
    assert 0 < len(got) < 2000
    log = read_carmen(cut, strict=False)
    assert len(list(log)) >= len(got) - 1 and len(log.bad_lines) >= 1


def test_gzip_and_bzip2_by_magic(tmp_path):
    text = GOOD_ODOM + GOOD_FLASER
    (tmp_path / "a.txt").write_bytes(gzip.compress(text.encode()))
    (tmp_path / "b.txt").write_bytes(bz2.compress(text.encode()))
    for name in ("a.txt", "b.txt"):
        assert [type(r).__name__ for r in read_carmen(tmp_path / name)] == ["CarmenOdometry", "CarmenLaser"]


# ------------------------------------------------------------------------------------ relations


def test_read_relations_intel(shared_data):
    rel = read_relations(shared_data / "intel" / "intel.relations")
    assert len(rel) == 2984
    assert np.unique(np.concatenate([rel.t1, rel.t2])).size == 1791
    assert rel.t1[0] == 976052905.167303 and rel.t2[0] == 976052911.885496
    np.testing.assert_array_equal(rel.xytheta[0], [-0.056990, -0.128430, -1.682210])
    np.testing.assert_array_equal(rel.xyz[:, 2], 0.0)


def test_relations_round_trip_and_errors(tmp_path):
    rel = Relations(t1=np.array([1.5, 2.25]), t2=np.array([2.25, 3.0]), xyz=np.array([[1.0, 0.1, 0.0], [0.3, -0.2, 0.0]]), rpy=np.array([[0, 0, 0.1], [0, 0, -0.3]]))
    write_relations(tmp_path / "r.relations", rel)
    back = read_relations(tmp_path / "r.relations")
    for f in ("t1", "t2", "xyz", "rpy"):
        np.testing.assert_array_equal(getattr(back, f), getattr(rel, f))
    (tmp_path / "bad.relations").write_text("1 2 0 0 0 0 0 0\n1 2 0 0 0 0 0\n")
    with pytest.raises(FormatError, match="expected 8 fields") as exc:
        read_relations(tmp_path / "bad.relations")
    assert exc.value.line == 2
    (tmp_path / "nan.relations").write_text("1 2 nan 0 0 0 0 0\n")
    with pytest.raises(FormatError, match="non-finite"):
        read_relations(tmp_path / "nan.relations")


def test_metric_hand_computed():
    """Two relations; E = (P1⁻¹P2)·Δ*⁻¹ worked by hand.

    P(0) = (0, 0, 0), P(1) = (1, 0, 90°). Relation 0: Δ* = (1, 0, 0) → D = (1, 0, 90°),
    t_E = t_D − R(90°)·(1, 0) = (1, 0) − (0, 1) = (1, −1): ‖t_E‖ = √2, angle 90°.
    Relation 1: Δ* = D exactly → 0, 0°.
    """
    rel = Relations(t1=np.array([0.0, 0.0]), t2=np.array([1.0, 1.0]), xyz=np.array([[1.0, 0, 0], [1.0, 0, 0]]), rpy=np.array([[0, 0, 0.0], [0, 0, math.pi / 2]]))
    m = relations_metric([0.0, 1.0], [[0.0, 0.0, 0.0], [1.0, 0.0, math.pi / 2]], rel)
    np.testing.assert_allclose(m.trans_errors, [math.sqrt(2), 0.0], atol=1e-12)
    np.testing.assert_allclose(m.rot_errors, [90.0, 0.0], atol=1e-12)
    assert m.trans_mean == pytest.approx(math.sqrt(2) / 2) and m.trans_std == pytest.approx(1.0)
    assert m.rot_mean == pytest.approx(45.0) and m.rot_std == pytest.approx(90 / math.sqrt(2))
    assert m.trans_sq_mean == pytest.approx(1.0) and m.trans_sq_std == pytest.approx(math.sqrt(2))
    assert m.rot_sq_mean == pytest.approx(4050.0) and m.count == 2 and m.missing.size == 0


def _metric_jaxlie(stamps, poses, rel):
    """Independent reference: the same order with jaxlie's SE2 group operations."""
    idx = {t: i for i, t in enumerate(stamps)}
    tr, rot = [], []
    for k in range(len(rel)):
        P1 = jaxlie.SE2.from_xy_theta(*poses[idx[rel.t1[k]]])
        P2 = jaxlie.SE2.from_xy_theta(*poses[idx[rel.t2[k]]])
        D = jaxlie.SE2.from_xy_theta(*rel.xytheta[k])
        E = (P1.inverse() @ P2) @ D.inverse()
        tr.append(float(jnp.linalg.norm(E.translation())))
        rot.append(abs(math.degrees(float(E.rotation().as_radians()))))
    return np.array(tr), np.array(rot)


def test_metric_matches_jaxlie_and_is_invariant():
    rng = np.random.default_rng(1)
    n = 12
    stamps = np.cumsum(rng.uniform(0.1, 1.0, n)) + 1e9
    poses = np.column_stack([rng.normal(0, 3, n), rng.normal(0, 3, n), rng.uniform(-np.pi, np.pi, n)])
    i, j = rng.integers(0, n, 20), rng.integers(0, n, 20)
    rel = Relations(t1=stamps[i], t2=stamps[j], xyz=np.column_stack([rng.normal(0, 1, 20), rng.normal(0, 1, 20), np.zeros(20)]),
                    rpy=np.column_stack([np.zeros(20), np.zeros(20), rng.uniform(-3, 3, 20)]))
    m = relations_metric(stamps, poses, rel)
    tr, rot = _metric_jaxlie(stamps, poses, rel)
    np.testing.assert_allclose(m.trans_errors, tr, atol=1e-9)
    np.testing.assert_allclose(m.rot_errors, rot, atol=1e-9)
    assert m.trans_std == pytest.approx(np.std(tr, ddof=1))
    # left-invariance: moving the whole trajectory rigidly changes nothing
    G = jaxlie.SE2.from_xy_theta(5.0, -2.0, 1.1)
    moved = np.asarray(jfusion.geometry.se2_xytheta(G @ jaxlie.SE2.from_xy_theta(poses[:, 0], poses[:, 1], poses[:, 2])))
    m2 = relations_metric(stamps, moved, rel)
    np.testing.assert_allclose(m2.trans_errors, m.trans_errors, atol=1e-9)
    np.testing.assert_allclose(m2.rot_errors, m.rot_errors, atol=1e-9)
    # poses given as a batched SE2 give the same result; so does any order of the poses
    m3 = relations_metric(stamps, jaxlie.SE2.from_xy_theta(poses[:, 0], poses[:, 1], poses[:, 2]), rel)
    np.testing.assert_allclose(m3.trans_errors, m.trans_errors, atol=1e-6)
    perm = rng.permutation(n)
    np.testing.assert_allclose(relations_metric(stamps[perm], poses[perm], rel).trans_errors, m.trans_errors)
    # relations generated from the poses themselves give zero error
    D = [np.asarray(jfusion.geometry.se2_xytheta(jaxlie.SE2.from_xy_theta(*poses[a]).inverse() @ jaxlie.SE2.from_xy_theta(*poses[b]))) for a, b in zip(i, j)]
    D = np.array(D)
    exact = Relations(t1=stamps[i], t2=stamps[j], xyz=np.column_stack([D[:, 0], D[:, 1], np.zeros(20)]), rpy=np.column_stack([np.zeros(20), np.zeros(20), D[:, 2]]))
    z = relations_metric(stamps, poses, exact)
    assert z.trans_mean < 1e-9 and z.rot_mean < 1e-7


def test_metric_matching_tolerance_and_missing():
    stamps = np.array([10.0, 11.0, 12.0])
    poses = np.zeros((3, 3))
    rel = Relations(t1=np.array([10.0, 10.0005, 10.0]), t2=np.array([11.0, 12.0, 99.0]), xyz=np.zeros((3, 3)), rpy=np.zeros((3, 3)))
    m = relations_metric(stamps, poses, rel)
    np.testing.assert_array_equal(m.evaluated, [0])
    np.testing.assert_array_equal(m.missing, [1, 2])
    m = relations_metric(stamps, poses, rel, tolerance=1e-3)
    np.testing.assert_array_equal(m.missing, [2])
    with pytest.raises(DegenerateError, match="none of the 3 relations"):
        relations_metric([50.0, 60.0], np.zeros((2, 3)), rel)
    with pytest.raises(InputError, match="duplicate"):
        relations_metric([10.0, 10.0], np.zeros((2, 3)), rel)


def test_intel_odometry_metric(intel_odometry, shared_data):
    """The raw odometry of intel.clf against intel.relations: large, as odometry drifts."""
    stamps, poses = intel_odometry
    rel = read_relations(shared_data / "intel" / "intel.relations")
    m = relations_metric(stamps, poses, rel)
    print(m)
    assert m.count == 2984 and m.missing.size == 0  # every relation stamp is a FLASER stamp
    # E = (P1⁻¹·P2)·Δ*⁻¹ (Cartographer's order)
    assert m.trans_mean == pytest.approx(7.373, abs=0.005)
    assert m.trans_std == pytest.approx(14.459, abs=0.005)
    assert m.rot_mean == pytest.approx(39.17, abs=0.05)
    assert m.rot_std == pytest.approx(53.80, abs=0.05)
    # SOURCE.md's quick check (7.37 ± 14.35 m, 39.2 ± 53.8 deg) used the other order, Δ*⁻¹·(P1⁻¹P2),
    # whose translational error is ‖t_D − t*‖; the rotational error is the same in both orders.
    index = {t: k for k, t in enumerate(stamps)}
    p1 = poses[[index[t] for t in rel.t1]]
    p2 = poses[[index[t] for t in rel.t2]]
    c, s = np.cos(p1[:, 2]), np.sin(p1[:, 2])
    dx, dy = p2[:, 0] - p1[:, 0], p2[:, 1] - p1[:, 1]
    other = np.hypot(c * dx + s * dy - rel.xyz[:, 0], -s * dx + c * dy - rel.xyz[:, 1])
    assert other.mean() == pytest.approx(7.37, abs=0.005) and np.std(other, ddof=1) == pytest.approx(14.35, abs=0.005)


# ------------------------------------------------------------------------------------ info


def test_info_intel(intel):
    t0 = time.process_time()
    info = describe(intel["path"])
    elapsed = time.process_time() - t0
    assert info["format"] == "carmen" and info["compression"] == "bzip2"
    assert info["laser_scans"] == INTEL_SCANS and info["odometry"] == INTEL_ODOM
    recs = intel["records"]
    stamps = [r.ipc_timestamp for r in recs]
    assert info["duration_s"] == max(stamps) - min(stamps)
    assert info["duration_s"] == pytest.approx(2691.3, abs=0.1)
    (g,) = info["scan_geometry"]
    assert g["beams"] == 180 and g["fov_deg"] == pytest.approx(180.0) and g["angle_increment_deg"] == pytest.approx(1.0)
    assert info["valid_range_m"] == pytest.approx([0.20, 26.37])
    assert json.loads(json.dumps(info))["laser_scans"] == INTEL_SCANS
    assert "laser_scans: 13631" in format_info(info)
    assert elapsed < 30  # CPU seconds; ~2 s measured


def test_info_other_files(shared_data, tmp_path):
    rel = describe(shared_data / "intel" / "intel.relations")
    assert rel["format"] == "relations" and rel["relations"] == 2984 and rel["timestamps"] == 1791
    gfs = describe(shared_data / "intel" / "intel.gfs.log.gz")
    assert gfs["laser_scans"] == 910 and gfs["skipped_messages"] == {"NEFF": 910} and gfs["compression"] == "gzip"
    bad = tmp_path / "bad.log"
    bad.write_text(GOOD_ODOM + "FLASER 3 1 2\n" + GOOD_FLASER)
    info = describe(bad)
    assert info["bad_lines"] == 1 and info["first_bad_lines"][0]["line"] == 2 and info["laser_scans"] == 1
    with pytest.raises(FileNotFoundError):
        describe(tmp_path / "missing.log")
    (tmp_path / "noise.bin").write_bytes(np.random.default_rng(0).integers(0, 256, 5000, dtype=np.uint8).tobytes())
    with pytest.raises(FormatError, match="not a recognised"):
        describe(tmp_path / "noise.bin")
    (tmp_path / "folder").mkdir()
    with pytest.raises(FormatError, match="neither a ROS 2 bag"):
        describe(tmp_path / "folder")


def test_cli_info_json_smoke(shared_data):
    path = pathlib.Path(shared_data) / "intel" / "intel.clf.bz2"
    out = subprocess.run([sys.executable, "-m", "jfusion._cli", "info", str(path), "--json"], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    info = json.loads(out.stdout)
    assert info["laser_scans"] == INTEL_SCANS and info["duration_s"] == pytest.approx(2691.3, abs=0.1)
    err = subprocess.run([sys.executable, "-m", "jfusion._cli", "info", "/nonexistent/x.log"], capture_output=True, text=True, timeout=300)
    assert err.returncode == 1 and "error:" in err.stderr and "Traceback" not in err.stderr
