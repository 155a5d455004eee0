"""Test-only crash hook, imported at interpreter start by the processes that tests/test_distributed
spawns with this folder on ``PYTHONPATH`` (Python imports ``sitecustomize`` by itself).

With ``JAXATTN_TEST_CRASH_AFTER_TRIAL`` set to ``TRIAL`` or ``TRIAL:PROCESS``, it wraps
:meth:`jaxattn.files.resume.StateSaver.maybe_save` once ``jaxattn.files.resume`` is imported:
after the save of the train state of ``TRIAL`` trials (its background writes waited for, and a
barrier so that process 0's save is complete), every process of the run (or process ``PROCESS``
alone) kills itself with SIGKILL, as ``kill -9`` would. Without the variable it does nothing.
The wrap is made at import of ``jaxattn.files.resume`` (not here), so that a process that never
imports it, the supervisor of a multi-process run, imports nothing of the project.
"""

import importlib.abc
import importlib.util
import os
import sys

CRASH_ENV = "JAXATTN_TEST_CRASH_AFTER_TRIAL"
TARGET = "jaxattn.files.resume"


def _wrap(module) -> None:
    import signal

    from jaxattn.trainer import distributed

    at, _, who = os.environ[CRASH_ENV].partition(":")
    save = module.StateSaver.maybe_save

    def maybe_save(self, progress, final=False, writes=None):
        saved = save(self, progress, final=final, writes=writes)
        if saved and str(progress.trial) == at:
            if writes is not None:
                writes.wait()
            distributed.agree(True)
            if who in ("", str(distributed.process_index())):
                os.kill(os.getpid(), signal.SIGKILL)
        return saved

    module.StateSaver.maybe_save = maybe_save


class _Loader(importlib.abc.Loader):
    def __init__(self, inner):
        self.inner = inner

    def create_module(self, spec):
        return self.inner.create_module(spec)

    def exec_module(self, module):
        self.inner.exec_module(module)
        _wrap(module)


class _Finder(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if name != TARGET:
            return None
        sys.meta_path.remove(self)
        try:
            spec = importlib.util.find_spec(name)
        finally:
            sys.meta_path.insert(0, self)
        if spec is not None and spec.loader is not None:
            spec.loader = _Loader(spec.loader)
        return spec


if os.environ.get(CRASH_ENV):
    sys.meta_path.insert(0, _Finder())
