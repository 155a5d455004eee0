"""jaxattn: attentive-depth switching learners and tasks in JAX.

The library is pure: it never prints, plots or touches files unless asked. Progress bars live
in :mod:`jaxattn.cli` and ``experiments/``; a results folder's files are written by
:mod:`jaxattn.outputs`, :mod:`jaxattn.resume` and :mod:`jaxattn.summary`, and figures by
:mod:`jaxattn.plots`, each only when the command or an experiment calls them.
"""

__version__ = "0.1.0"
