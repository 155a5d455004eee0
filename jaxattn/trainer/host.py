"""The XLA flags of a process, set before JAX starts its backend (no JAX import here).

* **One CPU instruction set.** XLA compiles for the host's instruction set, and the guiding
  arena's physics amplifies the last bits in which two instruction sets differ, so the same
  commit gave other guiding numbers on another x86-64 CPU. :data:`CPU_ISA` caps XLA's CPU code
  generation at AVX2 (``--xla_cpu_max_isa``), which every x86-64 CPU the project targets has:
  the numbers are then bit for bit the same on any of them. ``import jaxattn`` sets it
  (:func:`pin_cpu_isa`) unless ``XLA_FLAGS`` already names an instruction set; it takes effect
  only if JAX's backend had not started before (docs/design.md, "The same numbers on every
  CPU"): XLA reads its flags once, when the backend starts. :func:`cpu_isa` says what this
  process's code is compiled for, and a cap that came too late says so (with a warning).
* **One set of BLAS kernels.** jaxlib's CPU linear algebra (the Cholesky factorisation of
  MJX's solver at every arena step) calls the OpenBLAS that scipy bundles, which picks its
  kernels for the host CPU when it loads, outside XLA's cap: :func:`pin_openblas_core` sets
  ``OPENBLAS_CORETYPE`` to :data:`OPENBLAS_CORE` (AVX2 and FMA kernels) on an x86-64 CPU that
  has them, unless it is set already; :func:`openblas_core` says what the loaded library uses.
* **Every core a device** and XLA CPU's concurrency-optimised scheduler off
  (:func:`configure`, what the command line does).
"""

from __future__ import annotations

import os
import platform
import re
import sys
import warnings

CPU_ISA = "AVX2"  # x86-64 CPU code generation, capped (XLA's --xla_cpu_max_isa)
ISA_FLAG = "xla_cpu_max_isa"
DEVICES_FLAG = "xla_force_host_platform_device_count"
SCHEDULER_FLAG = "xla_cpu_enable_concurrency_optimized_scheduler"
TOO_LATE = f"{CPU_ISA} cap not applied: JAX started before jaxattn"

OPENBLAS_CORE = "Haswell"  # OpenBLAS's AVX2 + FMA kernels (its OPENBLAS_CORETYPE name)


def _cpu_flags() -> set[str]:
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("flags"):
                    return set(line.split(":", 1)[1].split())
    except OSError:
        pass
    return set()


def pin_openblas_core() -> None:
    """Set ``OPENBLAS_CORETYPE`` to :data:`OPENBLAS_CORE` on an x86-64 CPU with AVX2 and FMA,
    unless it names a core type already (a user's own wins). It takes effect only if no
    OpenBLAS has loaded yet (scipy, numpy and jaxlib load theirs on first use)."""
    if is_x86_64() and "OPENBLAS_CORETYPE" not in os.environ and {"avx2", "fma"} <= _cpu_flags():
        os.environ["OPENBLAS_CORETYPE"] = OPENBLAS_CORE


def openblas_core() -> str | None:
    """The kernels of scipy's bundled OpenBLAS (the one jaxlib's CPU LAPACK calls), as OpenBLAS
    names them (``"Haswell"``), whether or not it is loaded yet (it is loaded here if not: it
    chooses them when it loads); None where there is none or it cannot be asked."""
    import ctypes
    import glob
    import importlib.util

    spec = importlib.util.find_spec("scipy")
    if spec is None or not spec.submodule_search_locations:
        return None
    site = os.path.dirname(list(spec.submodule_search_locations)[0])
    for path in sorted(glob.glob(os.path.join(site, "scipy.libs", "libscipy_openblas*.so"))):
        try:
            lib = ctypes.CDLL(path)
        except OSError:
            continue
        for name in ("scipy_openblas_get_corename", "openblas_get_corename"):
            fn = getattr(lib, name, None)
            if fn is not None:
                fn.restype = ctypes.c_char_p
                return fn().decode()
    return None


# XLA_FLAGS as they were when JAX's backend started, where it started before pin_cpu_isa ran
# (a process that computed with jax before importing jaxattn); None: the backend started later.
_started_with: str | None = None


def is_x86_64() -> bool:
    return platform.machine().lower() in ("x86_64", "amd64")


def with_cpu_isa(flags: str) -> str:
    """``flags`` (XLA_FLAGS) with the instruction set capped at :data:`CPU_ISA` on an x86-64
    machine, unless they name one already."""
    if ISA_FLAG in flags or not is_x86_64():
        return flags
    return f"{flags} --{ISA_FLAG}={CPU_ISA}".strip()


def backend_started() -> bool:
    """Whether JAX's backend has started in this process (never imports JAX)."""
    bridge = sys.modules.get("jax._src.xla_bridge")
    started = getattr(bridge, "backends_are_initialized", None)
    return bool(started and started())


def pin_cpu_isa() -> None:
    """Cap this process's XLA CPU code generation at :data:`CPU_ISA` (:func:`with_cpu_isa`). If
    JAX's backend has started already, the cap reaches only child processes: one warning says
    so, and :func:`cpu_isa` reports the flags the backend started with."""
    global _started_with
    flags = os.environ.get("XLA_FLAGS", "")
    if _started_with is None and backend_started():
        _started_with = flags
        if _isa_in(flags) is None and is_x86_64():
            warnings.warn(f"{TOO_LATE}; its XLA compiles for this host's CPU", RuntimeWarning, 3)
    os.environ["XLA_FLAGS"] = with_cpu_isa(flags)


def _isa_in(flags: str) -> str | None:
    found = re.search(rf"--{ISA_FLAG}=(\S+)", flags)
    return found.group(1) if found else None


def cpu_isa() -> str:
    """The instruction set XLA compiles CPU code for in this process: the ``XLA_FLAGS`` cap,
    else ``"host"`` (the host's own, off x86-64 or where a user set none), and
    ``"host (AVX2 cap not applied: JAX started before jaxattn)"`` where JAX's backend started,
    without a cap of the user's, before ``import jaxattn`` could set one."""
    if _started_with is None:
        return _isa_in(os.environ.get("XLA_FLAGS", "")) or "host"
    isa = _isa_in(_started_with)
    if isa is None and is_x86_64():
        return f"host ({TOO_LATE})"
    return isa or "host"


def configure(cpu_devices: int | None = None) -> None:
    """Expose every CPU core (or ``cpu_devices``) as a JAX device (the trainer spreads sets
    over devices), turn off XLA CPU's concurrency-optimised scheduler, under which vmapped MJX
    rollouts of 2,048 or more worlds hung after compiling with jax 0.10.2, and cap the
    instruction set (:func:`with_cpu_isa`); must run before JAX starts its backend. A user's
    own XLA_FLAGS settings win, except over ``cpu_devices``."""
    flags = os.environ.get("XLA_FLAGS", "")
    if cpu_devices is not None:
        flags = " ".join(f for f in flags.split() if DEVICES_FLAG not in f)
        flags = f"{flags} --{DEVICES_FLAG}={cpu_devices}"
    if DEVICES_FLAG not in flags:
        n = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
        flags = f"{flags} --{DEVICES_FLAG}={n or 1}"
    if SCHEDULER_FLAG not in flags:
        flags = f"{flags} --{SCHEDULER_FLAG}=false"
    os.environ["XLA_FLAGS"] = with_cpu_isa(flags.strip())
