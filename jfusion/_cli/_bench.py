"""``jfusion bench``: the benchmark suite, as ratios against the reference tools, in one run."""

from __future__ import annotations

import argparse
import os
import platform
import subprocess
import sys
import time


def register(sub) -> None:
    p = sub.add_parser(
        "bench",
        help="run the benchmarks (ratios against OpenCV/scipy/Open3D measured in the same run)",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        description=(
            "Time jfusion's kernels and solvers against the tool a user would pick instead.\n"
            "ratio = reference_ms / jfusion_ms: above 1 means jfusion is faster.\n\n"
            "examples:\n"
            "  jfusion bench --quick\n"
            "  jfusion bench --json bench.json\n"
            "  jfusion bench --suite kernels"
        ),
    )
    p.add_argument("--quick", action="store_true", help="short version (fewer sizes and repeats)")
    p.add_argument("--json", metavar="FILE", help="write the rows (and run metadata) as JSON")
    p.add_argument("--suite", action="append", help="run only this suite (repeatable)")
    p.set_defaults(func=_run)


def _commit() -> str | None:
    try:
        out = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True, timeout=5)
        return out.stdout.strip() or None
    except (OSError, subprocess.SubprocessError):
        return None


def _fmt(x, nd=3):
    if x is None:
        return "-"
    if isinstance(x, float):
        return f"{x:.{nd}g}" if abs(x) < 1e-3 or abs(x) >= 1e4 else f"{x:.{nd}f}"
    return str(x)


def _run(args) -> int:
    import jax

    from .. import __version__
    from .._bench import SUITES, device_name, run_suites
    from ..errors import InputError

    names = args.suite or SUITES
    unknown = [n for n in names if n not in SUITES]
    if unknown:
        raise InputError(f"--suite: unknown suite(s) {unknown}; available: {SUITES}")
    device = device_name()
    meta = {
        "jfusion": __version__,
        "jax": jax.__version__,
        "device": device,
        "device_count": jax.device_count(),
        "python": platform.python_version(),
        "machine": platform.machine(),
        "commit": _commit(),
        "quick": bool(args.quick),
        "date": time.strftime("%Y-%m-%d"),
        "suites": list(names),
        "malloc": os.environ.get("GLIBC_TUNABLES") or "default",
    }
    command = "jfusion bench" + (" --quick" if args.quick else "") + "".join(f" --suite {n}" for n in args.suite or [])
    n_dev = meta["device_count"]
    print(f"# {command} · {meta['date']} · device: {device}, {n_dev} JAX device{'s' if n_dev > 1 else ''} · "
          f"jax {meta['jax']} · jfusion {__version__}" + (f" ({meta['commit']})" if meta["commit"] else "")
          + f" · malloc: {meta['malloc']}", flush=True)
    t0 = time.perf_counter()
    cpu0 = time.process_time()
    suite_s: dict[str, float] = {}
    suite_cpu_s: dict[str, float] = {}
    clock = {"name": None, "t": t0, "cpu": cpu0}

    def lap() -> None:
        name = clock["name"]
        suite_s[name] = time.perf_counter() - clock["t"]
        suite_cpu_s[name] = time.process_time() - clock["cpu"]
        print(f"#   {name}: {suite_s[name]:.1f} s wall, {suite_cpu_s[name]:.1f} s CPU", file=sys.stderr, flush=True)

    def progress(name: str) -> None:
        if clock["name"] is not None:
            lap()
        clock.update(name=name, t=time.perf_counter(), cpu=time.process_time())
        print(f"# suite {name} ...", file=sys.stderr, flush=True)

    rows = run_suites(names, quick=args.quick, progress=progress)
    lap()
    total_s = time.perf_counter() - t0
    cpu_s = time.process_time() - cpu0
    header = ["name", "size", "jfusion_ms", "reference", "reference_ms", "ratio", "error", "device"]
    table = [[r.name, r.size, _fmt(r.jfusion_ms), r.reference, _fmt(r.reference_ms), _fmt(r.ratio, 2), _fmt(r.error, 2), r.device]
             for r in rows]
    widths = [max(len(h), *(len(t[i]) for t in table)) if table else len(h) for i, h in enumerate(header)]
    print(" | ".join(h.ljust(w) for h, w in zip(header, widths)))
    print("-|-".join("-" * w for w in widths))
    for t in table:
        print(" | ".join(c.ljust(w) for c, w in zip(t, widths)))
    print(f"# {len(rows)} rows in {total_s:.1f} s wall ({cpu_s:.0f} s CPU, all threads) on {device} ("
          + ", ".join(f"{n} {suite_s[n]:.0f} s" for n in names) + ")")
    if args.json:
        from ..io import write_json

        meta.update(
            total_s=round(total_s, 1),
            cpu_s=round(cpu_s, 1),
            suite_s={n: round(v, 1) for n, v in suite_s.items()},
            suite_cpu_s={n: round(v, 1) for n, v in suite_cpu_s.items()},
        )
        write_json(args.json, [dict(r.as_dict(), meta=meta) for r in rows])
    return 0
