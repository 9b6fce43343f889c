"""Taichi runtime lifecycle: the one place that calls ``ti.init``.

Importing taichi_garment never initialises Taichi; call :func:`init` first. ``ti.init``
wipes every Taichi allocation, so each Model/State records the runtime generation it was
built in and refuses to run in a later one (see :func:`check_generation`).
"""

from __future__ import annotations

import contextlib
import enum
import os
import sys

import taichi as ti


class Arch(enum.Enum):
    """Compute backend. AUTO picks a GPU when Taichi finds one, else the CPU."""

    AUTO = "auto"
    CPU = "cpu"
    GPU = "gpu"
    CUDA = "cuda"
    VULKAN = "vulkan"
    METAL = "metal"


_TI_ARCH = {
    Arch.CPU: "cpu",
    Arch.GPU: "gpu",
    Arch.CUDA: "cuda",
    Arch.VULKAN: "vulkan",
    Arch.METAL: "metal",
}

_generation = 0
_arch: Arch | None = None


class NotInitializedError(RuntimeError):
    """Raised when a Taichi-side object is used before :func:`init`."""


def init(
    arch: str | Arch = Arch.AUTO,
    *,
    seed: int = 0,
    debug: bool = False,
    num_threads: int | None = None,
    offline_cache: bool = True,
    log_level: str = "warn",
    kernel_profiler: bool = False,
    fast_math: bool = True,
) -> Arch:
    """Initialise (or re-initialise) the Taichi runtime and return the arch in use.

    Args:
        arch: "auto", "cpu", "gpu", "cuda", "vulkan" or "metal" (or an :class:`Arch`).
            "auto" tries a GPU and falls back to the CPU; an explicit GPU arch that
            Taichi cannot start raises ``RuntimeError``.
        seed: seed of Taichi's in-kernel RNG (the solver itself draws no random numbers).
        debug: Taichi debug mode (bounds checks; slow).
        num_threads: CPU threads; default all cores, or two per core on machines with at
            most two (see :func:`default_cpu_threads`).
        offline_cache: keep compiled kernels on disk so later processes start fast.
        log_level: Taichi log level.
        kernel_profiler: Taichi's kernel profiler (``ti.profiler``), for benchmarks.
        fast_math: Taichi's fast math. With it LLVM may sum a particle's contacts with
            several accumulators, so the order of the pairs in contact depends on the
            other pairs between them in its neighbour list, and another list margin can
            change a result at the rounding level (1e-7 m after one frame of the washer
            pile; chaotic motion makes that another end state). False keeps IEEE order:
            the margin then changes the cost only, bit for bit (the same 334 frames of a
            washer retrieval at 3 and 6 mm), at no measured cost.

    Re-initialising invalidates every Model, State and Control built before.
    """
    global _generation, _arch
    try:
        requested = arch if isinstance(arch, Arch) else Arch(str(arch).lower())
    except ValueError:
        valid = ", ".join(a.value for a in Arch)
        raise ValueError(f"unknown arch {arch!r}; valid: {valid}") from None
    kwargs = dict(
        random_seed=int(seed),
        debug=bool(debug),
        offline_cache=bool(offline_cache),
        log_level=getattr(ti, log_level.upper(), ti.WARN),
        default_fp=ti.f32,
        default_ip=ti.i32,
        # The solver unrolls its colour loop (one parallel pass per colour) on purpose.
        unrolling_limit=0,
        fast_math=bool(fast_math),
        kernel_profiler=bool(kernel_profiler),
    )
    if num_threads is None and os.environ.get("TAICHI_GARMENT_THREADS"):
        num_threads = int(os.environ["TAICHI_GARMENT_THREADS"])
    if num_threads is None:
        num_threads = default_cpu_threads()
    kwargs["cpu_max_num_threads"] = int(num_threads)
    if requested is Arch.AUTO:
        requested_ti = _auto_arch()
    else:
        requested_ti = _TI_ARCH[requested]
    target = getattr(ti, requested_ti)
    # ti.init prints "Starting on arch=..." to stdout: keep stdout for the CLIs' output.
    with contextlib.redirect_stdout(sys.stderr):
        ti.init(arch=target, **kwargs)
    actual = ti.lang.impl.current_cfg().arch
    if requested not in (Arch.AUTO, Arch.CPU) and actual in (ti.x64, ti.arm64):
        raise RuntimeError(f"arch {requested.value!r} requested but Taichi found no such device")
    _arch = Arch.CPU if actual in (ti.x64, ti.arm64) else _arch_from_ti(actual)
    _generation += 1
    return _arch


def default_cpu_threads(cores: int | None = None) -> int:
    """Taichi CPU threads when none are asked for: one per core, two per core on machines
    with at most two cores.

    Every parallel loop of a substep hands chunks to the thread pool and waits for the
    last; on small (virtual) machines a worker that wakes late stalls the whole loop, and a
    spare worker per core takes its chunks meanwhile. Measured on a 2-core VM
    (``benchmarks/cloth_step.py``): 5 dropped sheets 1.6-1.9 s wall per simulated second
    with 4 threads against 2.0-2.3 s with 2, 10 sheets 3.5 s against 4.9 s.
    """
    cores = cores if cores is not None else (os.cpu_count() or 1)
    return 2 * cores if cores <= 2 else cores


def _auto_arch() -> str:
    """The GPU backend a plain ``ti.gpu`` would try, chosen without probing: on machines
    with no GPU driver Taichi 1.7's own fallback chain can crash the process (Vulkan)."""
    import ctypes.util
    import platform

    if platform.system() == "Darwin" and platform.machine() == "arm64":
        return "metal"
    if ctypes.util.find_library("cuda") or os.path.exists("/dev/nvidiactl"):
        return "cuda"
    return "cpu"


def _arch_from_ti(actual) -> Arch:
    for arch, name in _TI_ARCH.items():
        if arch is not Arch.GPU and actual == getattr(ti, name, None):
            return arch
    return Arch.GPU


def current_arch() -> Arch:
    """The arch of the running runtime; raises :class:`NotInitializedError` before init."""
    require_init()
    assert _arch is not None
    return _arch


def is_initialized() -> bool:
    return _generation > 0


def require_init() -> int:
    """Return the current runtime generation, or raise a one-line error before init."""
    if _generation == 0:
        raise NotInitializedError("Taichi is not initialised: call taichi_garment.init() first")
    return _generation


def check_generation(generation: int, what: str = "object") -> None:
    """Raise if ``generation`` belongs to an earlier ``init`` (its arrays are gone)."""
    if generation != _generation:
        raise NotInitializedError(
            f"this {what} was built before the last taichi_garment.init(); rebuild it"
        )


def ensure_init(arch: str | Arch = Arch.AUTO, **kwargs) -> Arch:
    """Initialise only if nobody has yet; return the arch in use."""
    if not is_initialized():
        return init(arch, **kwargs)
    return current_arch()
