"""Outputs: PLY/GLB/PCD clouds and meshes, occupancy grids (PNG, map_server), JSON, atomic writes."""

import dataclasses
import json
import os
import stat
import struct

import cv2
import jax.numpy as jnp
import numpy as np
import pytest
import trimesh

from jfusion.errors import FormatError, InputError
from jfusion.io import (
    OccupancyGrid,
    atomic_write,
    describe,
    pack_rgb,
    read_cloud,
    read_grid_png,
    read_json,
    read_map_server,
    read_mesh,
    read_pcd,
    to_jsonable,
    unpack_rgb,
    write_cloud,
    write_figure,
    write_grid_png,
    write_json,
    write_map_server,
    write_mesh,
    write_pcd,
)


@pytest.fixture
def cloud():
    rng = np.random.default_rng(0)
    pts = rng.normal(size=(200, 3)) * [3.0, 2.0, 0.5]
    cols = rng.integers(0, 256, size=(200, 3)).astype(np.uint8)
    return pts, cols


def _f32(x):
    return np.asarray(x, np.float32).astype(np.float64)


# ------------------------------------------------------------------------------------ PCD


def test_read_acfr_pcd(shared_data):
    files = sorted((shared_data / "acfr-cam2dlidar" / "lasers").glob("*.pcd"))
    assert len(files) == 5
    for f in files:
        c = read_pcd(f)
        # independent reference: the ASCII body with numpy, rgb reinterpreted as uint32 bits
        lines = f.read_text().splitlines()
        body = np.array([l.split() for l in lines[lines.index("DATA ascii") + 1 :] if l.strip()], dtype=np.float64)
        np.testing.assert_array_equal(c.points, _f32(body[:, :3]))
        bits = body[:, 3].astype(np.float32).view(np.uint32)
        np.testing.assert_array_equal(c.colors, np.stack([(bits >> 16) & 255, (bits >> 8) & 255, bits & 255], -1))
        assert 490 < len(c) < 520 and np.all(c.points[:, 2] == 0) and np.all(c.valid)
        assert np.hypot(c.points[:, 0], c.points[:, 1]).max() < 10.0  # SOURCE.md: ranges up to ≈ 9.8 m
        assert list(c.fields) == ["x", "y", "z", "rgb"]


@pytest.mark.parametrize("binary", [True, False])
def test_pcd_round_trip(tmp_path, cloud, binary):
    pts, cols = cloud
    path = tmp_path / "c.pcd"
    write_pcd(path, pts, colors=cols, binary=binary)
    back = read_cloud(path)
    np.testing.assert_array_equal(back.points, _f32(pts))
    np.testing.assert_array_equal(back.colors, cols)
    if binary:  # the body is PCL's point-major little-endian float32 layout
        raw = path.read_bytes()
        body = raw[raw.index(b"DATA binary\n") + len(b"DATA binary\n") :]
        arr = np.frombuffer(body, dtype="<f4").reshape(200, 4)
        np.testing.assert_array_equal(arr[:, :3], pts.astype(np.float32))
        np.testing.assert_array_equal(arr[:, 3].view("<u4"), (cols[:, 0].astype(np.uint32) << 16) | (cols[:, 1].astype(np.uint32) << 8) | cols[:, 2])
    plain = tmp_path / "p.pcd"
    write_pcd(plain, pts, binary=binary)
    assert read_pcd(plain).colors is None


def _lzf_literals(data: bytes) -> bytes:
    """A valid LZF stream made of literal runs only (≤ 32 bytes each)."""
    out = bytearray()
    for i in range(0, len(data), 32):
        chunk = data[i : i + 32]
        out.append(len(chunk) - 1)
        out += chunk
    return bytes(out)


def test_pcd_binary_compressed(tmp_path, cloud):
    pts, _ = cloud
    pts = pts[:10].astype(np.float32)
    intensity = np.arange(10, dtype=np.float32)
    field_major = pts[:, 0].tobytes() + pts[:, 1].tobytes() + pts[:, 2].tobytes() + intensity.tobytes()
    comp = _lzf_literals(field_major)
    head = ("VERSION 0.7\nFIELDS x y z intensity\nSIZE 4 4 4 4\nTYPE F F F F\nCOUNT 1 1 1 1\nWIDTH 10\nHEIGHT 1\n"
            "VIEWPOINT 0 0 0 1 0 0 0\nPOINTS 10\nDATA binary_compressed\n").encode()
    path = tmp_path / "c.pcd"
    path.write_bytes(head + struct.pack("<II", len(comp), len(field_major)) + comp)
    c = read_pcd(path)
    np.testing.assert_array_equal(c.points, pts.astype(np.float64))
    np.testing.assert_array_equal(c.fields["intensity"], intensity)
    # a back reference: 'A' then "copy 9 bytes from 1 back" expands to ten 'A's (overlapping copy)
    from jfusion.io._clouds import _lzf_decompress

    assert _lzf_decompress(bytes([0, 65, (7 << 5) | 0, 0, 0]), 10, "x") == b"A" * 10
    with pytest.raises(FormatError, match="decompressed"):
        _lzf_decompress(bytes([0, 65]), 5, "x")


@pytest.mark.parametrize(
    "mutate, match",
    [
        (lambda h, b: (h.replace(b"FIELDS x y z rgb\n", b""), b), "no FIELDS"),
        (lambda h, b: (h.replace(b"DATA binary", b"DATA weird"), b), "DATA 'weird'"),
        (lambda h, b: (h, b[: len(b) // 2]), "binary data"),
        (lambda h, b: (h.replace(b"TYPE F F F F", b"TYPE F F F Q"), b), "unsupported TYPE"),
        (lambda h, b: (h.split(b"DATA")[0], b""), "DATA line"),
    ],
)
def test_pcd_bad_files(tmp_path, cloud, mutate, match):
    pts, cols = cloud
    path = tmp_path / "c.pcd"
    write_pcd(path, pts, colors=cols)
    raw = path.read_bytes()
    cut = raw.index(b"DATA binary\n") + len(b"DATA binary\n")
    h, b = mutate(raw[:cut], raw[cut:])
    path.write_bytes(h + b)
    with pytest.raises(FormatError, match=match) as exc:
        read_pcd(path)
    assert str(path) in str(exc.value)


def test_pack_rgb_round_trip():
    c = np.array([[0, 0, 0], [255, 255, 255], [1, 2, 3], [200, 0, 7]], dtype=np.uint8)
    packed = pack_rgb(c)
    assert packed.dtype == np.float32
    np.testing.assert_array_equal(unpack_rgb(packed), c)
    np.testing.assert_array_equal(packed.view(np.uint32), [0, 0xFFFFFF, 0x010203, 0xC80007])


# ------------------------------------------------------------------------------------ PLY / GLB


@pytest.mark.parametrize("binary", [True, False])
def test_ply_cloud_opened_by_trimesh(tmp_path, cloud, binary):
    pts, cols = cloud
    path = tmp_path / "c.ply"
    write_cloud(path, pts, colors=cols, binary=binary)
    ref = trimesh.load(str(path))
    np.testing.assert_allclose(ref.vertices, pts, rtol=1e-6, atol=1e-6)
    np.testing.assert_array_equal(np.asarray(ref.colors)[:, :3], cols)
    back = read_cloud(path)
    np.testing.assert_allclose(back.points, pts, atol=1e-6)
    np.testing.assert_array_equal(back.colors, cols)


def test_glb_cloud_and_float_colours(tmp_path, cloud):
    pts, cols = cloud
    path = tmp_path / "c.glb"
    write_cloud(path, pts, colors=cols / 255.0)
    scene = trimesh.load(str(path))
    (geom,) = scene.geometry.values()
    np.testing.assert_allclose(geom.vertices, pts, atol=1e-6)
    back = read_cloud(path)
    np.testing.assert_array_equal(back.colors, cols)
    assert describe(path)["format"] == "glb" and describe(path)["vertices"] == 200


@pytest.mark.parametrize("suffix", [".ply", ".glb"])
def test_mesh_round_trip(tmp_path, suffix):
    box = trimesh.creation.box(extents=(2.0, 1.0, 0.5))
    v, f = np.asarray(box.vertices), np.asarray(box.faces)
    vc = (np.arange(v.shape[0] * 3).reshape(-1, 3) * 7 % 256).astype(np.uint8)
    path = tmp_path / f"m{suffix}"
    write_mesh(path, v, f, vertex_colors=vc)
    back = read_mesh(path)
    np.testing.assert_allclose(back.vertices, v, atol=1e-6)
    np.testing.assert_array_equal(back.faces, f)
    np.testing.assert_array_equal(back.vertex_colors, vc)
    ref = trimesh.load(str(path), force="mesh")
    assert ref.is_watertight and ref.volume == pytest.approx(1.0, rel=1e-6)
    with pytest.raises(InputError, match="faces"):
        write_mesh(path, v, f + 100)


def test_open3d_cross_check(tmp_path, cloud):
    o3d = pytest.importorskip("open3d")
    pts, cols = cloud
    for name in ("c.pcd", "c.ply"):
        write_cloud(tmp_path / name, pts, colors=cols)
        pc = o3d.io.read_point_cloud(str(tmp_path / name))
        np.testing.assert_allclose(np.asarray(pc.points), pts, atol=1e-6)
        np.testing.assert_allclose(np.asarray(pc.colors), cols / 255.0, atol=1e-6)


def test_cloud_bad_input(tmp_path, cloud):
    pts, cols = cloud
    (tmp_path / "junk.ply").write_bytes(b"ply\nformat nonsense\n")
    with pytest.raises(FormatError, match="trimesh"):
        read_cloud(tmp_path / "junk.ply")
    with pytest.raises(InputError, match="suffix"):
        write_cloud(tmp_path / "c.xyz", pts)
    with pytest.raises(InputError, match="colors"):
        write_cloud(tmp_path / "c.ply", pts, colors=cols.astype(float))  # floats must be in [0, 1]
    bad = pts.copy()
    bad[3, 1] = np.nan
    with pytest.raises(InputError, match="non-finite"):
        write_cloud(tmp_path / "c.pcd", bad)


# ------------------------------------------------------------------------------------ grids


@pytest.fixture
def grid():
    rng = np.random.default_rng(5)
    p = rng.uniform(0, 1, (30, 40))
    known = rng.uniform(size=(30, 40)) > 0.2
    return OccupancyGrid(probability=p, known=known, resolution=0.05, origin=np.array([-1.0, -0.75, 0.0]))


def test_grid_png_round_trip(tmp_path, grid):
    write_grid_png(tmp_path / "g.png", grid)
    back = read_grid_png(tmp_path / "g.png", resolution=0.05, origin=grid.origin)
    np.testing.assert_array_equal(back.known, grid.known)
    np.testing.assert_allclose(back.probability[grid.known], grid.probability[grid.known], atol=0.5 / 255 + 1e-12)
    img = cv2.imread(str(tmp_path / "g.png"), cv2.IMREAD_UNCHANGED)
    assert img.shape == (30, 40, 4)
    # image row 0 is the top of the map: the highest y, i.e. the grid's last row
    assert img[0, 0, 0] == round(255 * (1 - grid.probability[-1, 0]))


def test_map_server_round_trip(tmp_path, grid):
    pgm = write_map_server(tmp_path / "map.yaml", grid)
    assert pgm.name == "map.pgm" and pgm.read_bytes().startswith(b"P5")
    doc = json.loads(json.dumps(__import__("yaml").safe_load((tmp_path / "map.yaml").read_text())))
    assert doc["image"] == "map.pgm" and doc["resolution"] == 0.05 and doc["origin"] == [-1.0, -0.75, 0.0]
    img = cv2.imread(str(pgm), cv2.IMREAD_UNCHANGED)
    assert set(np.unique(img)) <= {0, 205, 254}  # map_saver's trinary values
    back = read_map_server(tmp_path / "map.yaml")
    occ = grid.known & (grid.probability >= 0.65)
    free = grid.known & (grid.probability <= 0.196)
    np.testing.assert_array_equal(back.known, occ | free)
    np.testing.assert_array_equal(back.probability[back.known] == 1.0, occ[back.known])
    assert back.resolution == 0.05 and np.array_equal(back.origin, grid.origin)
    np.testing.assert_array_equal(back.occupancy()[occ], 100)
    np.testing.assert_array_equal(back.occupancy()[~(occ | free)], -1)
    info = describe(tmp_path / "map.yaml")
    assert info["format"] == "map_server" and info["occupied"] == int(occ.sum()) and info["unknown"] == int((~(occ | free)).sum())


def test_map_server_negate_and_scale(tmp_path):
    img = np.array([[0, 128, 255]], dtype=np.uint8)
    cv2.imwrite(str(tmp_path / "m.pgm"), img)
    (tmp_path / "neg.yaml").write_text("image: m.pgm\nresolution: 0.1\norigin: [0, 0, 0]\nnegate: 1\noccupied_thresh: 0.65\nfree_thresh: 0.196\n")
    g = read_map_server(tmp_path / "neg.yaml")
    np.testing.assert_array_equal(g.known[0], [True, False, True])
    np.testing.assert_array_equal(g.probability[0, [0, 2]], [0.0, 1.0])  # negated: white is occupied
    (tmp_path / "sc.yaml").write_text("image: m.pgm\nresolution: 0.1\norigin: [0, 0, 0]\nmode: scale\n")
    g = read_map_server(tmp_path / "sc.yaml")
    p_mid = (255 - 128) / 255
    assert g.known.all() and g.probability[0, 1] == pytest.approx((p_mid - 0.196) / (0.65 - 0.196))
    (tmp_path / "bad.yaml").write_text("resolution: 0.1\norigin: [0, 0, 0]\n")
    with pytest.raises(FormatError, match="missing key 'image'"):
        read_map_server(tmp_path / "bad.yaml")
    (tmp_path / "gone.yaml").write_text("image: nothere.pgm\nresolution: 0.1\norigin: [0, 0, 0]\n")
    with pytest.raises(FormatError, match="does not exist"):
        read_map_server(tmp_path / "gone.yaml")


def test_grid_from_votes():
    votes = np.array([[0.0, 2.0], [np.nan, 8.0]])
    g = OccupancyGrid.from_array(votes, resolution=0.1, scale=4.0)
    np.testing.assert_array_equal(g.known, [[True, True], [False, True]])
    np.testing.assert_array_equal(g.probability, [[0.0, 0.5], [0.5, 1.0]])
    with pytest.raises(InputError, match="probability"):
        OccupancyGrid(probability=np.full((2, 2), 1.5), known=np.ones((2, 2), bool))


# ------------------------------------------------------------------------------------ JSON, atomic


@dataclasses.dataclass
class _Report:
    name: str
    values: np.ndarray


def test_json_reports(tmp_path):
    obj = {
        "jax": jnp.arange(3.0),
        "np": np.array([[1, 2], [3, 4]], dtype=np.int32),
        "scalar": np.float32(0.5),
        "nan": float("nan"),
        "arr_nan": np.array([1.0, np.inf]),
        "report": _Report("r", np.zeros(2)),
        "tuple": (1, "a", None, True),
    }
    write_json(tmp_path / "r.json", obj)
    back = read_json(tmp_path / "r.json")
    assert back == {
        "jax": [0.0, 1.0, 2.0], "np": [[1, 2], [3, 4]], "scalar": 0.5, "nan": None, "arr_nan": [1.0, None],
        "report": {"name": "r", "values": [0.0, 0.0]}, "tuple": [1, "a", None, True],
    }
    with pytest.raises(InputError, match="no JSON form"):
        to_jsonable(object())
    (tmp_path / "bad.json").write_text('{\n  "a": 1,\n  "b": \n}\n')
    with pytest.raises(FormatError, match="invalid JSON") as exc:
        read_json(tmp_path / "bad.json")
    assert exc.value.line == 4


def test_atomic_write_keeps_old_file_on_crash(tmp_path):
    target = tmp_path / "out.txt"
    target.write_text("old\n")
    with pytest.raises(RuntimeError):
        with atomic_write(target) as fh:
            fh.write("new, half")
            raise RuntimeError("crash")
    assert target.read_text() == "old\n"
    assert [p.name for p in tmp_path.iterdir()] == ["out.txt"]  # no temporary left behind
    with atomic_write(target, mode="wb") as fh:
        fh.write(b"new\n")
    assert target.read_bytes() == b"new\n"
    with pytest.raises(InputError, match="does not exist"):
        write_json(tmp_path / "no" / "dir.json", {})


def test_atomic_write_gives_open_permissions(tmp_path):
    """A new file gets 0o666 less the umask (not mkstemp's 0o600); a replaced file keeps its mode."""
    old_mask = os.umask(0o027)
    try:
        write_json(tmp_path / "new.json", {"a": 1})
        assert stat.S_IMODE((tmp_path / "new.json").stat().st_mode) == 0o640
    finally:
        os.umask(old_mask)
    kept = tmp_path / "kept.json"
    kept.write_text("{}\n")
    kept.chmod(0o604)
    write_json(kept, {"b": 2})
    assert stat.S_IMODE(kept.stat().st_mode) == 0o604 and read_json(kept) == {"b": 2}


def test_write_figure(tmp_path):
    from matplotlib.figure import Figure

    fig = Figure(figsize=(2, 2))
    fig.add_subplot().plot([0, 1], [1, 0])
    write_figure(tmp_path / "f.png", fig, dpi=50)
    img = cv2.imread(str(tmp_path / "f.png"))
    assert img.shape == (100, 100, 3)
