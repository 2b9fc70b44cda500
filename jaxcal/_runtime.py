"""Process-wide settings, made only when asked: `configure_runtime`.

Importing jaxcal changes nothing in the user's process. The command line, the benchmarks and
the tests call `configure_runtime()` first; a library user calls it (or at least turns on
float64) before identifying anything. Entry points that identify parameters check float64 and
say how to turn it on (`require_x64`).
"""

from __future__ import annotations

import ctypes
import os
import sys
from pathlib import Path

import jax

# Measured on CPU (benchmarks/): XLA's CPU fusion emitters duplicate the DGM's long
# elementwise chains across fusions (vmapped sweeps ~25x slower, a 12-axis chain compiling in
# minutes instead of ~1 s); more than one OpenBLAS thread makes XLA's LAPACK calls (the
# solvers' QR) fight NumPy's threads over the cores (calibrate 2 s -> 40 ms on 2 cores).
XLA_CPU_FLAGS = "--xla_cpu_use_fusion_emitters=false"
BLAS_THREAD_VARIABLES = ("OPENBLAS_NUM_THREADS",)
DEFAULT_CACHE_DIR = Path("~/.cache/jaxcal/xla")
# glibc mallopt parameters (malloc.h): M_TRIM_THRESHOLD, M_MMAP_MAX, M_ARENA_MAX.
_M_TRIM_THRESHOLD, _M_MMAP_MAX, _M_ARENA_MAX = -1, -4, -8
KEEP_FREED_BYTES = 1 << 30  # freed memory kept for reuse below this (not handed back)
# Only compilations at least this long go to the persistent cache (small ones are cheaper to
# redo than to read back).
CACHE_MIN_COMPILE_SECONDS = 0.2
# XLA compiler options for programs that run once or a few times per command on small data
# (the set-up projections, the structural analysis's W, report sizes, the solve of a
# calibration of a few hundred rows): without LLVM's optimisation passes they compile in
# about half the time, where their run time is milliseconds either way (measured in
# docs/performance.md, "Fourth round"). Results agree to rounding (an iterative solve: to its
# tolerance, tests/test_solver_steps.py).
QUICK_COMPILE = {"xla_backend_optimization_level": 0}


def available_cores() -> int:
    """The CPU cores this process may run on (its affinity mask where the OS has one)."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        return os.cpu_count() or 1


def configure_runtime(
    *,
    x64: bool = True,
    xla_flags: bool = True,
    blas_threads: int | None = 1,
    cache_dir: str | Path | None = DEFAULT_CACHE_DIR,
    cpu_devices: int | None = None,
    allocator: bool = True,
) -> dict:
    """Set up this process for jaxcal's measured defaults; returns what was set.

    Args:
        x64: turn on JAX's float64 mode (identification needs it).
        xla_flags: add ``--xla_cpu_use_fusion_emitters=false`` to ``XLA_FLAGS`` unless the
            user set that flag. Effective only before JAX creates its CPU backend (the first
            computation), so call this early.
        blas_threads: ``OPENBLAS_NUM_THREADS`` unless already set (None: leave it). Effective
            only for an OpenBLAS not loaded yet (SciPy imported before this keeps its threads:
            solves then run 2-3x slower on this project's machines).
        cache_dir: JAX's persistent compilation cache, so a command-line run reuses the
            compiled kinematics of earlier runs (None: leave the cache alone; the environment
            variable ``JAXCAL_CACHE_DIR`` overrides the folder, ``JAXCAL_CACHE_DIR=off``
            disables it). A cache already configured by the user is kept.
        cpu_devices: how many CPU devices JAX shows (``jax_num_cpu_devices``; default: one
            per core this process may use, `available_cores`), unless the user set it or
            ``--xla_force_host_platform_device_count``. Why: a Monte Carlo study splits its
            trials over the devices, one compiled loop per core (`jaxcal.TrialRunner`); on one
            device a trial's small arrays leave the second core idle (measured, 2 cores,
            method-2 trials of 100 configurations: 364-410 -> 737-884 trials/s). Everything
            else runs on the first device as before, with every core for its own operations.
            Effective only before JAX creates its CPU backend.
        allocator: on Linux with glibc, have malloc keep large freed blocks for reuse (one
            arena, no separate mappings, up to `KEEP_FREED_BYTES` kept) instead of mapping
            fresh memory for each large buffer. Why: XLA allocates its large buffers anew at
            every call; mapped fresh, each page is faulted in again (W of 100,000 poses, two
            149 MB buffers: 72,664 page faults a call, about a third of its time; measured
            2.3-2.8 -> 1.35-1.6 us per configuration). The process then keeps up to 1 GiB of
            freed memory. Effective only before JAX starts its threads (call this first).
    """
    done: dict = {}
    if allocator and sys.platform.startswith("linux") and _tune_glibc_malloc():
        done["malloc"] = f"one arena, no mmap, trim above {KEEP_FREED_BYTES} bytes"
    user_devices = "xla_force_host_platform_device_count" in os.environ.get("XLA_FLAGS", "")
    if not user_devices and jax.config.jax_num_cpu_devices == -1:
        count = int(cpu_devices) if cpu_devices is not None else available_cores()
        if count > 1:
            try:
                jax.config.update("jax_num_cpu_devices", count)
                done["jax_num_cpu_devices"] = count
            except RuntimeError:  # the CPU backend already exists: its devices stay
                pass
    if xla_flags:
        flags = os.environ.get("XLA_FLAGS", "")
        if "xla_cpu_use_fusion_emitters" not in flags:
            os.environ["XLA_FLAGS"] = f"{flags} {XLA_CPU_FLAGS}".strip()
            done["XLA_FLAGS"] = os.environ["XLA_FLAGS"]
    if blas_threads is not None:
        for name in BLAS_THREAD_VARIABLES:
            if name not in os.environ:
                os.environ[name] = str(int(blas_threads))
                done[name] = os.environ[name]
    if x64:
        jax.config.update("jax_enable_x64", True)
        done["jax_enable_x64"] = True
    if cache_dir is not None:
        folder = os.environ.get("JAXCAL_CACHE_DIR", str(cache_dir))
        if folder != "off" and not jax.config.jax_compilation_cache_dir:
            path = Path(folder).expanduser()
            try:
                path.mkdir(parents=True, exist_ok=True)
            except OSError:  # a read-only home: run without the cache
                path = None
            if path is not None:
                jax.config.update("jax_compilation_cache_dir", str(path))
                jax.config.update(
                    "jax_persistent_cache_min_compile_time_secs", CACHE_MIN_COMPILE_SECONDS
                )
                done["compilation_cache"] = str(path)
    return done


def _tune_glibc_malloc() -> bool:
    """The `configure_runtime` allocator settings; False where there is no glibc."""
    try:
        libc = ctypes.CDLL("libc.so.6")
        libc.gnu_get_libc_version  # noqa: B018 (glibc only)
    except (OSError, AttributeError):
        return False
    settings = ((_M_ARENA_MAX, 1), (_M_MMAP_MAX, 0), (_M_TRIM_THRESHOLD, KEEP_FREED_BYTES))
    return all(libc.mallopt(option, value) == 1 for option, value in settings)


def x64_enabled() -> bool:
    return bool(jax.config.jax_enable_x64)


def require_x64(what: str) -> None:
    """Raise a ValueError naming the fix when float64 is off: identification in float32
    silently loses the digits a calibration is about (1e-5 m on 1 m is 1e-5 relative, near
    float32's resolution once squared in a Gauss-Newton step)."""
    if not x64_enabled():
        raise ValueError(
            f"{what} needs float64: call jaxcal.configure_runtime() (or "
            "jax.config.update('jax_enable_x64', True)) before using jaxcal"
        )
