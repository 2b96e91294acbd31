"""The main job: ``jfusion demo --out DIR`` on two_cubes meets System 1's acceptance figures."""

import json
import subprocess
import sys

import numpy as np
import pytest


@pytest.fixture(scope="module")
def demo_out(tmp_path_factory):
    out = tmp_path_factory.mktemp("demo")
    proc = subprocess.run(
        [sys.executable, "-m", "jfusion._cli", "demo", "--out", str(out)],
        capture_output=True, text=True, timeout=900,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    return out, proc.stdout


def test_demo_writes_its_outputs(demo_out):
    out, stdout = demo_out
    for name in ("report.json", "consistency.png", "occupancy.png", "model.glb"):
        assert (out / name).stat().st_size > 0, name
    assert "floating cube" in stdout
    import cv2
    import trimesh

    img = cv2.imread(str(out / "consistency.png"))
    assert img.shape == (480, 1280, 3)
    mesh = trimesh.load(out / "model.glb", force="mesh")
    assert len(mesh.faces) >= 2 * 4  # floor + at least three walls


def test_demo_report_meets_system1_figures(demo_out):
    out, _ = demo_out
    r = json.loads((out / "report.json").read_text())
    assert r["floating_obstacle"]["recall"] >= 0.85
    assert r["false_alarm_rate"] <= 0.02
    assert r["floor_obstacle"]["flagged_fraction"] <= 0.05
    assert r["occupancy"]["peak_error_m"] <= 0.10
    assert r["scan_match"]["trans_error_m"] <= 0.01
    assert r["scan_match"]["rot_error_deg"] <= 0.2
    # the image stage's motion: the scan match refined photometrically (~0.1 mm, 0.001° here)
    assert r["motion"]["refined"]
    assert r["motion"]["trans_error_m"] <= 0.001 and r["motion"]["rot_error_deg"] <= 0.01
    assert r["timing"]["pipeline_ms"] > 0 and r["timing"]["compile_s"] >= 0


def _despeckle_loops(mask, min_count, evidence):
    """Brute-force 3×3 counts with zero padding."""
    h, w = mask.shape
    out = np.zeros_like(mask)
    for y in range(h):
        for x in range(w):
            c = mask[max(y - 1, 0) : y + 2, max(x - 1, 0) : x + 2].sum()
            out[y, x] = (mask[y, x] and c >= min_count) or (evidence is not None and evidence[y, x] and c >= 5)
    return out


def test_despeckle_and_majority_fill_against_loops():
    import jax.numpy as jnp

    from jfusion.pipelines._structure import _despeckle

    rng = np.random.default_rng(0)
    mask = rng.random((17, 23)) < 0.45
    evidence = rng.random((17, 23)) < 0.8
    for ev in (None, evidence):
        got = np.asarray(_despeckle(jnp.asarray(mask), 4, None if ev is None else jnp.asarray(ev)))
        np.testing.assert_array_equal(got, _despeckle_loops(mask, 4, ev))
    # a one-pixel hole inside a region is filled; a hole without evidence stays empty
    block = np.zeros((7, 7), bool)
    block[1:6, 1:6] = True
    block[3, 3] = False
    ev = np.ones((7, 7), bool)
    assert np.asarray(_despeckle(jnp.asarray(block), 4, jnp.asarray(ev)))[3, 3]
    ev[3, 3] = False
    assert not np.asarray(_despeckle(jnp.asarray(block), 4, jnp.asarray(ev)))[3, 3]


_SEEDS_SCRIPT = """
import json, sys
from jfusion import sim
from jfusion.pipelines._demo import evaluate_two_cubes, simulate_two_cubes, _two_cubes_scans
from jfusion.pipelines._structure import StructureConfig, scene_structure
world, _, _, frame1, frame2 = simulate_two_cubes(seed=0)
config = StructureConfig()
for seed in range(8):
    scan1, scan2 = _two_cubes_scans(world, seed)
    result = scene_structure(scan1, frame1.gray, scan2, frame2.gray, rig=world.rig, camera1=world.camera, config=config)
    print(json.dumps(dict(seed=seed, **evaluate_two_cubes(world, frame1, frame2, result, config=config))), flush=True)
"""


@pytest.mark.slow
def test_seeds_0_to_7_meet_the_contract():
    # one process like the CLI (float32, compiled once), scan-noise seeds 0-7. Before: seed 1 had
    # recall 0.849 (no majority fill), seed 4 a 0.143 m peak error (votes on faces only), seed 5
    # lost a cube face to the 5 cm line noise model (match 1.06 cm) and, with the face back, had
    # 2.6 % false alarms from its 0.91 cm laser-only match (no photometric refinement)
    proc = subprocess.run([sys.executable, "-c", _SEEDS_SCRIPT], capture_output=True, text=True, timeout=1200)
    assert proc.returncode == 0, proc.stderr[-3000:]
    reports = [json.loads(line) for line in proc.stdout.splitlines() if line.startswith("{")]
    assert [r["seed"] for r in reports] == list(range(8))
    for r in reports:
        where = f"seed {r['seed']}"
        assert r["floating_obstacle"]["recall"] >= 0.85, where
        assert r["false_alarm_rate"] <= 0.02, where
        assert r["floor_obstacle"]["flagged_fraction"] <= 0.05, where
        assert r["occupancy"]["peak_error_m"] <= 0.10, where
        assert r["scan_match"]["trans_error_m"] <= 0.01 and r["scan_match"]["rot_error_deg"] <= 0.2, where
        assert r["motion"]["refined"] and r["motion"]["trans_error_m"] <= 0.001, where
