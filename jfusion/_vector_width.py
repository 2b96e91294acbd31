"""Builds for 512-bit vectors on a CPU, for top-level calls of the NCC kernels.

XLA on a CPU asks LLVM for 256-bit vectors by default. That is LLVM's choice for general code on
CPUs whose clock drops under 512-bit instructions. The NCC is one long run of vector loads and
adds, and with 512-bit vectors an AVX-512 CPU runs it faster. Interleaved A/B runs on a 2-core
AVX-512 CPU, 640×480:

- single pair: 7×7 0.57 → 0.51 ms, 11×11 0.75 → 0.65;
- batch of 64: 0.58 → 0.51 and 0.79 → 0.69 ms per pair.

The System 1 pipeline gained 4 % (13.7 → 13.3 ms), and its rounding-level differences moved
one warp-valid edge pixel and the scan matcher's step count. So it keeps XLA's default build.
CPUs without AVX-512 compile the same code as before. jax accepts compiler options only on a
top-level jit, so :func:`dual_jit` keeps two builds: the tuned one for calls at top level with CPU
arrays, the plain one under any trace. Under a trace the function is traced into the caller's
program as usual (jit, vmap, grad, closed-over constants). The two builds' results differ by float
rounding only.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import Any

import jax

__all__ = ["CPU_OPTIONS", "dual_jit", "top_level_cpu"]

CPU_OPTIONS = {"xla_cpu_prefer_vector_width": 512}

# jax has no public test for "not under any trace"; should its private one move, every call takes
# the plain build (slower on an AVX-512 CPU, never wrong)
try:
    from jax._src.core import trace_state_clean as _trace_state_clean
except ImportError:
    _trace_state_clean = None


def top_level_cpu(*args: Any) -> bool:
    """Whether a call with these arguments (pytrees) may use a ``CPU_OPTIONS`` build: no trace is
    active (jax refuses compiler options on a nested jit, even when every argument is a closed-over
    constant) and the first array argument lives on a CPU (the default backend if none does)."""
    if _trace_state_clean is None or not _trace_state_clean():
        return False
    leaves = jax.tree.leaves(args)
    if any(isinstance(x, jax.core.Tracer) for x in leaves):
        return False
    first = next((x for x in leaves if isinstance(x, jax.Array)), None)
    platform = next(iter(first.devices())).platform if first is not None else jax.default_backend()
    return platform == "cpu"


def dual_jit(fun: Callable, *, jit: Callable = jax.jit, **jit_kwargs: Any) -> Callable:
    """``jit(fun, **jit_kwargs)`` twice, with and without ``CPU_OPTIONS``; each call takes the tuned
    build when :func:`top_level_cpu` says it may. ``jit`` may be ``eqx.filter_jit``."""
    plain = jit(fun, **jit_kwargs)
    tuned = jit(fun, compiler_options=CPU_OPTIONS, **jit_kwargs)

    @functools.wraps(fun)
    def call(*args, **kwargs):
        return (tuned if top_level_cpu(args, kwargs) else plain)(*args, **kwargs)

    return call
