"""Checkpoint writes on a background thread, in order, while the caller trains or draws."""

from __future__ import annotations

import time


class BackgroundWrites:
    """Checkpoint writes on one background thread, in the order they are given, while the
    caller goes on training or drawing figures (the writes are mostly orbax and file I/O).

    What is handed over must be the caller's to give away: host arrays it no longer changes. A
    write that failed is raised by the next :meth:`submit` or by :meth:`wait`, and the writes
    given after it are not made: the files on disk stay those of the writes before it (a train
    state saved after a snapshot that was lost would resume into a run without that snapshot).
    Leaving the ``with`` block waits for every write, also when the block raised (then a write's
    own error is dropped for the block's), so that nothing computed is lost to an early return.
    ``busy_s`` is the writer's time.
    """

    def __init__(self):
        self._pool = None
        self._pending: list = []
        self._failed: BaseException | None = None
        self.busy_s = 0.0

    def __enter__(self):
        import concurrent.futures

        self._pool = concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="jaxattn-writes")
        return self

    def submit(self, fn, *args) -> None:
        for f in [f for f in self._pending if f.done()]:
            self._pending.remove(f)
            f.result()

        def timed():
            if self._failed is not None:  # an earlier write failed: this one is not made
                raise self._failed
            t0 = time.perf_counter()
            try:
                fn(*args)
            except BaseException as err:
                self._failed = err
                raise
            finally:
                self.busy_s += time.perf_counter() - t0

        self._pending.append(self._pool.submit(timed))

    def wait(self) -> None:
        """Block until every write given so far is on disk; raise the first that failed."""
        pending, self._pending = self._pending, []
        for f in pending:
            f.result()

    def __exit__(self, kind, err, tb):
        try:
            if kind is None:
                self.wait()
            else:
                import concurrent.futures

                concurrent.futures.wait(self._pending)
        finally:
            self._pool.shutdown()
