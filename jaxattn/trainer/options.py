"""How the trainer compiles and lays out a chunk: one frozen dataclass, passed as an argument.

None of these choices changes a number a run computes (the equality tests of the two chunk
paths hold for every value); they trade compile time, run time and memory. A choice measured
better on some machine becomes a new default here, by hand, with its measurement in
BENCHMARKS.md.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

DRAWS_LAYOUTS = ("steps", "lanes")

# XLA's CPU backend at LLVM -O1 instead of its default -O2. For the capture task's chunk it
# compiles in about two thirds of the time and runs as fast (BENCHMARKS.md); the guiding task's
# heavier step runs slower, so it keeps the default. Without fast-math, LLVM's optimisation
# level changes no floating-point result: the golden checksum test pins that.
BACKENDS = ("auto", "xla", "pallas")  # how a chunk runs: train(backend=...), run.backend

FAST_CPU_COMPILE = {"xla_backend_optimization_level": 1}


@dataclass(frozen=True)
class CompileOptions:
    """Kernel and compile choices of :func:`jaxattn.trainer.train.train`.

    Attributes:
      block: runs per GPU program of the fused kernel, one lane each (128 runs: 4 warps).
      draws_layout: how the fused kernel's draws lie in memory: ``"steps"``, each step's draws
        of all lanes side by side (``[trials * steps, lanes]``: one load of a warp reads one
        cache line), or ``"lanes"``, each lane's draws of the chunk side by side
        (``[lanes, trials * steps]``: one sector read serves a lane's next 8 steps).
      prefetch: the fused kernel loads the draws one step ahead, so that their latency overlaps
        the step's chain of dependent table loads.
      threefry_kernel: lower the fused chunk's draws with JAX's threefry GPU kernel
        (``jax_threefry_gpu_kernel_lowering``: the same bits as XLA's ops, a shorter compile),
        for runs of at most ``threefry_kernel_max_run_trials`` runs x trials per device; longer
        runs keep XLA's ops, whose run time per draw is lower.
      two_programs: compile the fused chunk as two programs, its draws and its kernel, on two
        threads at once (the chunk's compile then takes about the longer of the two).
      draws_ahead_bytes: with two programs, the draws of the first chunks are dispatched while
        the kernel compiles, up to this many bytes per device; later chunks' draws are
        dispatched one chunk ahead.
      cpu_compiler_options: XLA options for compiling the chunk on a CPU (``compiler_options``
        of ``jax.stages.Lowered.compile``), e.g. :data:`FAST_CPU_COMPILE`; ignored elsewhere.
        Given as a mapping, kept as sorted ``(name, value)`` pairs so that options hash.
    """

    block: int = 128
    draws_layout: str = "steps"
    prefetch: bool = True
    threefry_kernel: bool = True
    threefry_kernel_max_run_trials: int = 500_000_000
    two_programs: bool = True
    draws_ahead_bytes: int = 1 << 30
    cpu_compiler_options: Any = field(default=())

    def __post_init__(self):
        if isinstance(self.block, bool) or not isinstance(self.block, int) or self.block < 1:
            raise ValueError(f"CompileOptions.block = {self.block!r}: must be an integer >= 1")
        if self.draws_layout not in DRAWS_LAYOUTS:
            raise ValueError(
                f"CompileOptions.draws_layout = {self.draws_layout!r}: must be one of "
                f"{', '.join(DRAWS_LAYOUTS)}"
            )
        for name in ("threefry_kernel_max_run_trials", "draws_ahead_bytes"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 0:
                raise ValueError(f"CompileOptions.{name} = {v!r}: must be an integer >= 0")
        opts = self.cpu_compiler_options
        opts = sorted(opts.items()) if isinstance(opts, Mapping) else sorted(tuple(opts or ()))
        object.__setattr__(self, "cpu_compiler_options", tuple(tuple(kv) for kv in opts))

    def compiler_options(self, platform: str) -> dict | None:
        """The ``compiler_options`` to compile a chunk with on ``platform``."""
        if platform != "cpu" or not self.cpu_compiler_options:
            return None
        return dict(self.cpu_compiler_options)

    def threefry_kernel_for(self, runs: int | None, trials: int | None) -> bool:
        """Whether the fused chunk's draws take threefry's GPU kernel for a run of ``runs`` per
        device x ``trials`` (None: unknown, taken as short)."""
        if runs is None or trials is None:
            return self.threefry_kernel
        return self.threefry_kernel and runs * trials <= self.threefry_kernel_max_run_trials


DEFAULT = CompileOptions()
