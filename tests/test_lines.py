"""Line extraction (SOI clustering, IEPF split-and-merge, TLS refit) and the local model builder.

Ground truth comes from an analytic ray caster over known polygons written here (independent of
jfusion.sim), and from jfusion.sim's two_cubes room; the SOI graph is checked against scipy.
"""

import math

import hypothesis.extra.numpy as hnp
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.sparse
import scipy.sparse.csgraph
import scipy.spatial
from hypothesis import given, settings
from hypothesis import strategies as st

import jfusion.sim as sim
from jfusion.errors import InputError
from jfusion.geometry import SE2
from jfusion.lines import LineParams, Segments, extract_lines, extract_lines_from_points, soi_clusters
from jfusion.model import LocalModel
from jfusion.scan import SICK_PLS, URG_04LX, LaserScan


# ------------------------------------------------------------------------------------------------
# An analytic 2D world: closed polygons, exact first hits.


def _box(cx, cy, w, h):
    p = np.array([[-w / 2, -h / 2], [w / 2, -h / 2], [w / 2, h / 2], [-w / 2, h / 2]]) + [cx, cy]
    return np.stack([p, np.roll(p, -1, 0)], 1)


ROOM = np.concatenate([_box(0.0, 0.0, 8.0, 6.0), _box(1.5, 1.0, 0.5, 0.5)])  # a room and a pillar


def raycast(walls, origin, heading, angles):
    """Exact range and wall index of each beam (inf / -1 on no hit)."""
    th = heading + angles
    u = np.stack([np.cos(th), np.sin(th)], -1)
    a, e = walls[:, 0], walls[:, 1] - walls[:, 0]

    def cross(x, y):
        return x[..., 0] * y[..., 1] - x[..., 1] * y[..., 0]

    den = cross(u[:, None, :], e[None])
    ao = a[None] - np.asarray(origin)
    with np.errstate(divide="ignore", invalid="ignore"):
        r = cross(ao, e[None]) / den
        s = cross(ao, u[:, None, :]) / den
    r = np.where((den != 0) & (r > 1e-9) & (s >= 0) & (s <= 1), r, np.inf)
    k = np.argmin(r, axis=1)
    rr = r[np.arange(len(th)), k]
    return rr, np.where(np.isfinite(rr), k, -1)


def visible_pieces(walls, origin, heading, angles, valid, kidx, r, inc, min_run=5):
    """Ground-truth visible pieces: runs of consecutive valid beams on the same wall.

    An end is the wall's vertex where the neighbouring run (of at least ``min_run`` beams, enough
    for a segment) hits the adjacent wall through it (a visible corner), else the noise-free hit
    of the run's extreme beam (occlusion, field of view).
    """
    th = heading + angles
    P = np.asarray(origin) + r[:, None] * np.stack([np.cos(th), np.sin(th)], -1)
    idx = np.flatnonzero(valid & np.isfinite(r))
    runs, start = [], 0
    for j in range(1, len(idx) + 1):
        if j == len(idx) or kidx[idx[j]] != kidx[idx[start]]:
            runs.append(idx[start:j])
            start = j
    out = []
    for q, run in enumerate(runs):
        w = kidx[run[0]]
        ends = []
        for b, nb in ((run[0], runs[q - 1] if q else None), (run[-1], runs[q + 1] if q + 1 < len(runs) else None)):
            e = P[b]
            if nb is not None and len(nb) >= min_run:
                for v in walls[w]:
                    shared = any(np.linalg.norm(v - v2) < 1e-9 for v2 in walls[kidx[nb[0]]])
                    if shared and np.linalg.norm(v - e) <= 3 * r[b] * inc:
                        e = v
            ends.append(e)
        out.append((len(run), ends[0], ends[1]))
    return out


def _scan(profile, rng, origin, heading, *, noise=True, invalid=0.0, walls=ROOM):
    r, k = raycast(walls, origin, heading, profile.angles())
    valid = np.isfinite(r) & (r < profile.range_max) & (rng.uniform(size=r.shape) >= invalid)
    r0 = np.where(np.isfinite(r), r, 0.0)
    sig = np.where(r0 <= profile.noise_knee, profile.noise_abs, profile.noise_rel * r0)
    rn = r0 + (rng.normal(size=r.shape) * sig if noise else 0.0)
    return profile.scan(np.where(valid, rn, 0.0)), valid, r, k


def _to_world(seg: Segments, origin, heading):
    ep = np.asarray(seg.endpoints)[np.asarray(seg.valid)]
    c, s = math.cos(heading), math.sin(heading)
    return ep @ np.array([[c, s], [-s, c]]) + np.asarray(origin)


def _end_errors(profile, *, trials, noise, invalid, seed, min_points=12):
    """Per end point distance to the ground truth, for pieces with ≥ min_points beams."""
    rng = np.random.default_rng(seed)
    errs, corner = [], []
    for _ in range(trials):
        origin = rng.uniform([-2.0, -1.5], [1.0, 1.5])
        heading = rng.uniform(-math.pi, math.pi)
        scan, valid, r, k = _scan(profile, rng, origin, heading, noise=noise, invalid=invalid)
        ep = _to_world(extract_lines(scan, LineParams.for_profile(profile)), origin, heading)
        for n, a, b in visible_pieces(ROOM, origin, heading, profile.angles(), valid, k, r, profile.angle_increment):
            if n < min_points:
                continue
            # the extracted segment whose end points are nearest to this piece's
            d = [max(np.linalg.norm(e[0] - a), np.linalg.norm(e[1] - b)) for e in ep]
            assert d, "a visible wall produced no segment"
            e = ep[int(np.argmin(d))]
            errs += [np.linalg.norm(e[0] - a), np.linalg.norm(e[1] - b)]
    return np.asarray(errs)


# ------------------------------------------------------------------------------------------------
# SOI clustering against scipy


def _soi_reference(p, max_link):
    D = scipy.spatial.distance.cdist(p, p)
    np.fill_diagonal(D, np.inf)
    r = D.min(axis=1)
    A = D <= r[:, None] + r[None, :]
    if max_link is not None:
        A &= D <= max_link
    _, lab = scipy.sparse.csgraph.connected_components(scipy.sparse.csr_matrix(A), directed=False)
    return lab


def _same_partition(a, b):
    pairs = set(zip(a.tolist(), b.tolist()))
    return len(pairs) == len(set(a.tolist())) == len(set(b.tolist()))


@pytest.mark.parametrize("max_link", [None, 0.3])
def test_soi_clusters_match_scipy_connected_components(max_link):
    rng = np.random.default_rng(0)
    centres = rng.uniform(-5, 5, (6, 2))
    p = np.concatenate([c + rng.normal(size=(30, 2)) * rng.uniform(0.05, 0.5) for c in centres])
    p = p[rng.permutation(len(p))]
    lab = soi_clusters(p, max_link_distance=max_link)
    ref = _soi_reference(p, max_link)
    assert _same_partition(lab, ref)
    assert len(set(lab.tolist())) > 1
    # labels are numbered in order of each cluster's first point
    firsts = [int(np.flatnonzero(lab == c)[0]) for c in range(lab.max() + 1)]
    assert firsts == sorted(firsts)


def test_soi_clusters_on_a_noisy_scan_match_scipy():
    rng = np.random.default_rng(1)
    scan, _, _, _ = _scan(SICK_PLS, rng, (-1.0, 0.2), 0.4, invalid=0.09)
    p = np.asarray(scan.points())[np.asarray(scan.valid)]
    assert _same_partition(soi_clusters(p, max_link_distance=0.5), _soi_reference(p, 0.5))


def test_soi_small_inputs():
    assert soi_clusters(np.zeros((0, 2))).shape == (0,)
    assert soi_clusters(np.zeros((1, 2))).tolist() == [0]
    # two far points are each other's nearest neighbour: linked unless the link is capped
    p = np.array([[0.0, 0.0], [10.0, 0.0]])
    assert soi_clusters(p).tolist() == [0, 0]
    assert soi_clusters(p, max_link_distance=1.0).tolist() == [0, 1]


# ------------------------------------------------------------------------------------------------
# Accuracy against the synthetic walls


def test_noise_free_end_points_are_exact():
    """Without noise, corners come out at the polygon's vertices and other ends on the last beam."""
    errs = _end_errors(SICK_PLS, trials=10, noise=False, invalid=0.0, seed=2)
    assert errs.size > 40
    assert errs.max() < 1e-6


def test_sick_noise_end_points_within_3cm():
    """SICK PLS, σ = 5 cm: the end points of the walls land within 3 cm of the true ones.

    Measured (40 poses, 242 ends): median 1.5 cm, 86 % within 3 cm, 93 % within 5 cm; the misses
    are ends that neither meet a corner nor face the sensor, where the line's offset error is
    stretched along a slanted beam. With 9 % invalid readings: 1.4 cm / 86 %; URG-04LX with 9 %
    invalid: 0.8 cm / 82 %.
    """
    errs = _end_errors(SICK_PLS, trials=12, noise=True, invalid=0.0, seed=3)
    assert np.median(errs) <= 0.02
    assert np.mean(errs <= 0.03) >= 0.75


@pytest.mark.parametrize("profile", [SICK_PLS, URG_04LX], ids=lambda p: p.name)
def test_robust_to_9_percent_invalid_readings(profile):
    errs = _end_errors(profile, trials=8, noise=True, invalid=0.09, seed=4)
    assert np.median(errs) <= 0.03
    assert np.mean(errs <= 0.05) >= 0.75


def test_invalid_readings_are_not_points_at_the_origin():
    rng = np.random.default_rng(5)
    scan, valid, _, _ = _scan(SICK_PLS, rng, (0.0, 0.0), 0.0, invalid=0.3)
    assert (~valid).sum() > 30
    seg = extract_lines(scan)
    ep = np.asarray(seg.endpoints)[np.asarray(seg.valid)]
    # every segment lies on a wall of the room, at least 0.7 m from the sensor
    assert seg.n_valid >= 3
    assert np.linalg.norm(ep, axis=-1).min() > 0.7


def test_one_wall():
    wall = np.array([[[2.0, -3.0], [2.0, 3.0]]])
    rng = np.random.default_rng(6)
    scan, *_ = _scan(SICK_PLS, rng, (0.0, 0.0), 0.0, walls=wall)
    seg = extract_lines(scan)
    assert int(seg.n_valid) == 1
    a, b = np.asarray(seg.endpoints[0])
    assert abs(a[0] - 2.0) < 0.03 and abs(b[0] - 2.0) < 0.03
    assert a[1] < -2.5 and b[1] > 2.5  # beam order: a is clockwise of b
    np.testing.assert_allclose(np.asarray(seg.normals[0]), [-1.0, 0.0], atol=0.02)  # faces the sensor
    assert int(seg.n_points[0]) > 100 and 0.01 < float(seg.rms[0]) < 0.06


def test_empty_and_all_invalid_scans():
    empty = LaserScan.from_ranges(np.zeros(0), angle_min=0.0, angle_increment=0.01)
    none_valid = SICK_PLS.scan(np.zeros(SICK_PLS.n_beams))
    for scan in (empty, none_valid):
        seg = extract_lines(scan)
        assert seg.capacity == 32 and int(seg.n_valid) == 0
        assert np.all(np.asarray(seg.endpoints) == 0)


@pytest.mark.parametrize("seed", range(8))
def test_two_cubes_room(seed):
    """jfusion.sim's System 1 room, from both robot poses: exactly the visible pieces.

    The floor cube hides the middle of the front wall, which is seen as two pieces (1.4 m apart,
    more than ``merge_gap``: they stay two), and shows two faces (yaw 20°) meeting at a corner.
    With ``LineParams()``'s σ = 5 cm (3× the simulated 1.7 cm) the cube's second face was lost on
    seed 5 at pose 2: an SOI cut left 3 of its points on the first face's cluster, IEPF's chord
    passed 14 cm from the corner (split threshold 15 cm) and the remaining 4 points were too few.
    """
    world = sim.two_cubes()
    prm = LineParams.for_profile(world.profile)
    (x0, y0), (x1, y1), _ = world.room
    for pose, key in enumerate(jax.random.split(jax.random.PRNGKey(seed))):
        scan = sim.simulate_scan(world.scene, world.T_world_laser(pose), world.profile, key=key)
        seg = extract_lines(scan, prm)
        T = world.T_world_laser(pose)
        ep = np.asarray(seg.endpoints)[np.asarray(seg.valid)]
        ep = np.asarray(T.apply(jnp.concatenate([ep, jnp.zeros(ep.shape[:-1] + (1,))], axis=-1)))[..., :2]
        front = [e for e in ep if np.all(np.abs(e[:, 0] - x1) < 0.06)]
        sides = [e for e in ep if np.all(np.abs(np.abs(e[:, 1]) - y1) < 0.06)]
        cube = [e for e in ep if np.linalg.norm(e.mean(axis=0) - [2.4, -0.45]) < 0.5]
        assert len(front) == 2 and len(sides) == 2 and len(cube) == 2, (pose, len(front), len(sides), len(cube))
        assert len(ep) == 6
        # the front pieces' outer ends are the room's corners (4.5, ±2.5)
        ys = np.concatenate([e[:, 1] for e in front])
        np.testing.assert_allclose([ys.min(), ys.max()], [y0, y1], atol=0.03)
        # the cube's faces meet at its corner nearest the sensor
        c = np.asarray(world.cubes["floor_cube"][0][:2])
        yaw = world.cubes["floor_cube"][2]
        corners = c + 0.25 * np.array([[math.cos(yaw + a) - math.sin(yaw + a), math.sin(yaw + a) + math.cos(yaw + a)]
                                       for a in (0, math.pi / 2, math.pi, 3 * math.pi / 2)])
        shared = cube[0][1]
        np.testing.assert_allclose(shared, cube[1][0])
        assert np.min(np.linalg.norm(corners - shared, axis=1)) < 0.05


# ------------------------------------------------------------------------------------------------
# Invariance, batching, parameters


@settings(max_examples=25, deadline=None)
@given(
    xytheta=hnp.arrays(np.float64, 3, elements=st.floats(-3.0, 3.0)),
    seed=st.integers(0, 2**16),
)
def test_extraction_commutes_with_rigid_motion(xytheta, seed):
    rng = np.random.default_rng(seed)
    scan, *_ = _scan(SICK_PLS, rng, (-0.5, 0.3), 0.7, invalid=0.05)
    p = np.asarray(scan.points())
    v = np.asarray(scan.valid)
    T = SE2.from_xy_theta(*xytheta)
    s0 = extract_lines_from_points(p, v)
    s1 = extract_lines_from_points(np.asarray(T.apply(p)), v, origin=np.asarray(T.translation()))
    assert int(s0.n_valid) == int(s1.n_valid) > 0
    moved = s0.transform(T)
    np.testing.assert_allclose(np.asarray(s1.endpoints), np.asarray(moved.endpoints), atol=1e-8)
    np.testing.assert_allclose(np.asarray(s1.normals), np.asarray(moved.normals), atol=1e-8)
    np.testing.assert_array_equal(np.asarray(s1.n_points), np.asarray(s0.n_points))


def test_batched_scans_give_stacked_segments():
    rng = np.random.default_rng(7)
    scans = [_scan(SICK_PLS, rng, (0.1 * i, 0.0), 0.1 * i)[0] for i in range(3)]
    batch = jax.tree.map(lambda *x: jnp.stack(x), *scans)
    seg = extract_lines(batch)
    assert seg.endpoints.shape == (3, 32, 2, 2)
    one = extract_lines(scans[1])
    np.testing.assert_allclose(np.asarray(seg.endpoints[1]), np.asarray(one.endpoints))


def test_capacity_keeps_the_best_supported_segments():
    rng = np.random.default_rng(8)
    scan, *_ = _scan(SICK_PLS, rng, (-1.0, 0.0), 0.3)
    full = extract_lines(scan)
    two = extract_lines(scan, LineParams(capacity=2))
    assert int(full.n_valid) > 2 and int(two.n_valid) == 2
    top = np.sort(np.asarray(full.n_points))[-2:]
    np.testing.assert_array_equal(np.sort(np.asarray(two.n_points)), top)


def test_line_params_for_profiles_and_bad_input():
    sick, urg = LineParams.for_profile(SICK_PLS), LineParams.for_profile("urg_04lx")
    assert sick.noise_abs == SICK_PLS.noise_abs and sick.noise_rel == 0.0 and sick.capacity == 32
    assert urg.noise_abs == 0.01 and urg.noise_rel == 0.01 and urg.capacity == 64
    np.testing.assert_allclose(urg.sigma([0.5, 4.0]), [0.01, 0.04])
    assert LineParams.for_profile(SICK_PLS, min_points=7).min_points == 7
    with pytest.raises(InputError, match="profile"):
        LineParams.for_profile("lms200")
    with pytest.raises(InputError, match="noise_abs"):
        LineParams(noise_abs=0.0)
    with pytest.raises(InputError, match="min_points"):
        LineParams(min_points=1)
    with pytest.raises(InputError, match="scan"):
        extract_lines(np.zeros(181))
    with pytest.raises(InputError, match="outside jit"):
        jax.jit(extract_lines)(SICK_PLS.scan(np.ones(181)))


def test_segments_from_endpoints():
    s = Segments.from_endpoints([[[0.0, 0.0], [2.0, 0.0]]], capacity=4)
    assert s.capacity == 4 and int(s.n_valid) == 1
    np.testing.assert_allclose(np.asarray(s.normals[0]), [0.0, 1.0])
    np.testing.assert_allclose(np.asarray(s.lengths()), [2.0, 0.0, 0.0, 0.0])
    with pytest.raises(InputError, match="zero length"):
        Segments.from_endpoints([[[1.0, 1.0], [1.0, 1.0]]])
    with pytest.raises(InputError, match="capacity"):
        Segments.from_endpoints(np.zeros((3, 2, 2)) + [[0.0], [1.0]], capacity=2)


# ------------------------------------------------------------------------------------------------
# The local model


def test_local_model_from_lines_jits_and_vmaps():
    rng = np.random.default_rng(9)
    scans = [_scan(SICK_PLS, rng, (0.2 * i, 0.0), 0.0)[0] for i in range(2)]
    seg = extract_lines(jax.tree.map(lambda *x: jnp.stack(x), *scans))
    model = jax.jit(jax.vmap(lambda s: LocalModel.from_lines(s, laser_height=0.35)))(seg)
    assert model.wall_a.shape == (2, 32, 2) and model.floor_z.shape == (2,)
    np.testing.assert_allclose(np.asarray(model.floor_z), -0.35)
    np.testing.assert_array_equal(np.asarray(model.wall_valid), np.asarray(seg.valid))
    np.testing.assert_allclose(np.asarray(model.wall_a), np.asarray(seg.endpoints[..., 0, :]))
    np.testing.assert_allclose(np.asarray(model.wall_b), np.asarray(seg.endpoints[..., 1, :]))
    one = LocalModel.from_lines(extract_lines(scans[0]), laser_height=0.35)
    assert one.capacity == 32 and int(one.n_walls) == int(seg.n_valid[0])
    with pytest.raises(InputError, match="laser_height"):
        LocalModel.from_lines(extract_lines(scans[0]), laser_height=0.0)
    with pytest.raises(InputError, match="Segments"):
        LocalModel.from_lines(np.zeros((3, 2, 2)), laser_height=0.35)
