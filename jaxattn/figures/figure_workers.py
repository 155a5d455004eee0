"""Figures drawn in worker processes beside the one that trains: how many
(:func:`figure_workers`), the pool (:class:`FigureWorkers`), and the imports and the first
figure a process pays once (:func:`import_in_background`, :func:`warm_figures`).

Nothing here runs at import; a figure is drawn only where a caller submits it.
"""

from __future__ import annotations

import os
import sys

import numpy as np


def import_in_background(*modules: str) -> None:
    """Import ``modules`` (e.g. the figure code) on a thread while the caller compiles and
    trains: XLA releases the interpreter, so the import costs no wall time on a second core."""
    import importlib
    import threading

    def load():
        for m in modules:
            importlib.import_module(m)

    threading.Thread(target=load, name="jaxattn-imports", daemon=True).start()


FIGURE_WORKERS_ENV = "JAXATTN_FIGURE_WORKERS"
FIGURE_WORKERS_MIN_CORES = 8


def figure_workers() -> int:
    """How many processes draw a run's figures beside the main one.

    ``JAXATTN_FIGURE_WORKERS`` if set (a whole number >= 0), else 3 on a machine of at least
    :data:`FIGURE_WORKERS_MIN_CORES` cores and 0 below. A worker's start (an interpreter that
    imports numpy, matplotlib and the figure code: seconds of one core) overlaps the compile
    and the training, which is free where cores are idle (a GPU host) but on the 2-core CPU
    would slow the training more than drawing in parallel saves.
    """
    value = os.environ.get(FIGURE_WORKERS_ENV)
    if value is None:
        return 3 if (os.cpu_count() or 1) >= FIGURE_WORKERS_MIN_CORES else 0
    try:
        n = int(value)
    except ValueError:
        n = -1
    if n < 0:
        from jaxattn.core.errors import ConfigError

        raise ConfigError(FIGURE_WORKERS_ENV, value, "must be a whole number >= 0")
    return n


def _figure_worker_start(modules: tuple[str, ...]) -> None:
    """In a figure worker, before anything else: no accelerator (a figure needs none, and a
    second process on the GPU would take its memory), then the figure modules."""
    import importlib

    os.environ["JAX_PLATFORMS"] = "cpu"
    if "jax" in sys.modules:
        sys.modules["jax"].config.update("jax_platforms", "cpu")
    for m in modules:
        importlib.import_module(m)
    warm_figures()


def warm_figures() -> None:
    """Draw one small figure into memory: what a process's first figure pays once (the font
    cache, text layout, the constrained layout engine, colour bars, the PNG encoder), paid by a
    figure worker while the command trains. Touches no file."""
    import io

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    x = np.arange(8.0)
    fig, (a, b) = plt.subplots(1, 2, figsize=(4, 2), layout="constrained")
    a.plot(x, x, label="σ² ẏ Δx")
    a.fill_between(x, x - 1, x + 1, alpha=0.2)
    a.legend()
    a.set_title("warm-up")
    fig.colorbar(b.imshow(np.outer(x, x), cmap="RdBu_r"), ax=b)
    fig.suptitle("σ² = 0.15")
    fig.savefig(io.BytesIO(), dpi=120, format="png")
    plt.close(fig)


def _figure_call(target: str, args: tuple):
    import importlib

    module, _, name = target.partition(":")
    return getattr(importlib.import_module(module), name)(*args)


def _inline(target: str, args: tuple):
    import concurrent.futures

    done = concurrent.futures.Future()
    try:
        done.set_result(_figure_call(target, args))
    except Exception as err:
        done.set_exception(err)
    return done


class FigureWorkers:
    """Files drawn by ``n`` spawned worker processes at once, or (``n = 0``) in this process.

    ``submit("module:function", *args)`` returns a future of ``function(*args)`` and
    :meth:`gather` waits for them all; the arguments travel pickled (NumPy arrays and configs,
    never JAX arrays). The workers start on entering the ``with`` block, so that they import
    (and draw a first figure, :func:`warm_figures`) while the caller compiles and trains;
    leaving it cancels what was not started and stops the workers, so the caller gathers
    first. With ``n = 0`` a call runs at submit, and its error is the future's.
    """

    def __init__(self, n: int, modules: tuple[str, ...] = ()):
        self.n, self.modules, self._pool = n, tuple(modules), None
        self._given: list = []  # (future, target, args) of every submit

    def __enter__(self):
        if self.n > 0:
            import concurrent.futures
            import multiprocessing

            self._pool = concurrent.futures.ProcessPoolExecutor(
                self.n,
                mp_context=multiprocessing.get_context("spawn"),
                initializer=_figure_worker_start,
                initargs=(self.modules,),
            )
            for _ in range(self.n):  # start every worker now (the pool starts them lazily)
                self._pool.submit(int)
        return self

    def submit(self, target: str, *args):
        if self._pool is not None:
            future = self._pool.submit(_figure_call, target, args)
        else:
            future = _inline(target, args)
        self._given.append((future, target, args))
        return future

    def gather(self) -> list:
        """The results of every call submitted so far, in order; a call whose worker process
        died (or that could not start: a broken pool) is run again in this process."""
        import concurrent.futures.process

        given, self._given = self._given, []
        out = []
        for future, target, args in given:
            try:
                out.append(future.result())
            except concurrent.futures.process.BrokenProcessPool:
                out.append(_inline(target, args).result())
        return out

    def __exit__(self, kind, err, tb):
        # The workers are stopped, not waited for: once the caller has its figures, what is
        # left of a worker is its interpreter's teardown, which writes nothing. (Left to end by
        # themselves, they would outlive a command that leaves with os._exit, waiting for work
        # that never comes.)
        if self._pool is None:
            return
        pool, self._pool = self._pool, None
        workers = list(getattr(pool, "_processes", {}).values())
        for p in workers:
            p.terminate()
        # (quick once they are gone; frees the pool's queues and their semaphores now, which
        # multiprocessing's resource tracker would otherwise report as leaked)
        pool.shutdown(wait=True, cancel_futures=True)
