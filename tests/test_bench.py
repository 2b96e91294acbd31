"""The benchmark machinery: ``Row`` and its ratio, ``time_ms``, ``run_suites`` on a tiny real suite
(jfusion's NCC against the OpenCV box-filter NCC at 640×480), and ``jfusion bench --json`` — the
row schema the issue defines (name, size, jfusion_ms, reference, reference_ms, ratio, error,
device), the run metadata and the device in the header. The full ``jfusion bench --quick`` (every
registered suite reports rows with a reference and a ratio) is the slow test at the end."""

import importlib
import json
import os
import subprocess
import sys
import time
import types

import numpy as np
import pytest

import jfusion._bench as bench
from jfusion._cli import main

ROW_KEYS = {"name", "size", "jfusion_ms", "reference", "reference_ms", "ratio", "error", "device"}


def _tiny_run(*, quick: bool):
    """A real, small suite: NCC 7×7 of one 640×480 pair against OpenCV, as the kernels suite does it."""
    import jax

    from jfusion._bench._kernels import _CvNCC, _textures
    from jfusion.kernels import ncc

    A, B = _textures(1)
    a, b = A[0], B[0]
    ref = _CvNCC(7)
    fn = jax.jit(lambda x, y: ncc(x, y, window=7).score)
    ja, jb = jax.device_put(a), jax.device_put(b)
    reps = 2 if quick else 5
    t_j = bench.time_ms(lambda: fn(ja, jb), repeats=reps)
    t_c = bench.time_ms(lambda: ref(a, b), repeats=reps)
    ours = np.asarray(fn(ja, jb))
    cv, ok = ref(a, b)
    both = ok & (ours >= -1.0)
    return [
        bench.Row("tiny ncc 7x7", "640x480", t_j, "OpenCV sepFilter2D box-filter NCC", t_c, float(np.max(np.abs(ours[both] - cv[both])))),
        bench.Row("tiny no reference", "1", t_j, "none", None),
    ]


@pytest.fixture()
def tiny_suite(monkeypatch):
    mod = types.ModuleType("jfusion._bench._tiny")
    mod.run = _tiny_run
    monkeypatch.setitem(sys.modules, "jfusion._bench._tiny", mod)
    monkeypatch.setattr(bench, "SUITES", ["tiny"])
    return mod


def test_row_ratio_and_dict():
    r = bench.Row("x", "1", 2.0, "ref", 5.0, 0.1)
    d = r.as_dict()
    assert ROW_KEYS <= set(d) and d["ratio"] == pytest.approx(2.5)
    assert d["device"] == bench.device_name()
    assert bench.Row("x", "1", 2.0, "ref", None).ratio is None
    assert bench.Row("x", "1", 0.0, "ref", 1.0).ratio is None


def test_time_ms_measures_the_call():
    ms = bench.time_ms(lambda: time.sleep(0.01), repeats=3, warmup=1)
    assert 9.0 <= ms < 200.0


def test_run_suites_rows(tiny_suite):
    seen = []
    rows = bench.run_suites(quick=True, progress=seen.append)
    assert seen == ["tiny"]
    assert [r.name for r in rows] == ["tiny ncc 7x7", "tiny no reference"]
    r = rows[0].as_dict()
    assert ROW_KEYS <= set(r)
    assert r["jfusion_ms"] > 0 and r["reference_ms"] > 0
    assert r["ratio"] == pytest.approx(r["reference_ms"] / r["jfusion_ms"])
    assert 0 <= r["error"] < 1e-4  # float32 NCC of the same windows


def test_cli_json_and_header(tiny_suite, tmp_path, capsys):
    path = tmp_path / "b.json"
    assert main(["bench", "--quick", "--suite", "tiny", "--json", str(path)]) == 0
    out = capsys.readouterr().out
    first = out.splitlines()[0]
    assert first.startswith("# jfusion bench --quick --suite tiny") and f"device: {bench.device_name()}" in first
    assert first.endswith(f"malloc: {os.environ.get('GLIBC_TUNABLES') or 'default'}")
    header = out.splitlines()[1].split("|")
    assert [h.strip() for h in header] == ["name", "size", "jfusion_ms", "reference", "reference_ms", "ratio", "error", "device"]
    rows = json.loads(path.read_text())
    assert len(rows) == 2
    for r in rows:
        assert ROW_KEYS <= set(r)
        assert r["device"] == bench.device_name()
        meta = r["meta"]
        assert meta["quick"] is True and meta["suites"] == ["tiny"] and meta["device"] == bench.device_name()
        assert {"jax", "jfusion", "date", "commit", "total_s", "suite_s", "device_count", "malloc"} <= set(meta)
    assert rows[0]["ratio"] == pytest.approx(rows[0]["reference_ms"] / rows[0]["jfusion_ms"])
    assert rows[1]["reference_ms"] is None and rows[1]["ratio"] is None


def test_cli_rejects_unknown_suite(tiny_suite, capsys):
    assert main(["bench", "--suite", "nope"]) == 1
    assert "unknown suite" in capsys.readouterr().err


def test_every_suite_module_exists():
    for name in bench.SUITES:
        assert callable(importlib.import_module(f"jfusion._bench._{name}").run), name


@pytest.mark.slow
def test_full_quick_bench(tmp_path):
    """``jfusion bench --quick --json`` runs every suite in under 5 minutes and every row has a
    reference tool with a time and a ratio."""
    path = tmp_path / "bench.json"
    t0 = time.perf_counter()
    out = subprocess.run([sys.executable, "-m", "jfusion._cli", "bench", "--quick", "--json", str(path)],
                         capture_output=True, text=True, timeout=900)
    elapsed = time.perf_counter() - t0
    assert out.returncode == 0, out.stderr[-3000:]
    rows = json.loads(path.read_text())
    assert set(rows[0]["meta"]["suites"]) == set(bench.SUITES)
    missing = [r["name"] for r in rows if r["reference_ms"] is None or r["ratio"] is None]
    assert not missing, f"rows without a reference time: {missing}"
    assert elapsed < 300, f"jfusion bench --quick took {elapsed:.0f} s"
