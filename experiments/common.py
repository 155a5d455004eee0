"""The name ``benchmarks/run.py`` imports ``versions`` and ``write_json`` by; both live in
:mod:`jaxattn.outputs`. Nothing is defined here: an experiment's output folder, resume, figure
workers and summary are :mod:`jaxattn.outputs`, :mod:`jaxattn.resume`,
:mod:`jaxattn.figure_workers`, :mod:`jaxattn.background_writes` and :mod:`jaxattn.summary`."""

from jaxattn.outputs import versions, write_json

__all__ = ["versions", "write_json"]
