"""jaxattn: attentive-depth switching learners and tasks in JAX.

The library is pure: it never prints, plots or touches files unless asked. Progress bars live
in :mod:`jaxattn.app.cli` and ``experiments/``; a results folder's files are written by
:mod:`jaxattn.files.outputs`, :mod:`jaxattn.files.resume` and :mod:`jaxattn.files.summary`, and
figures by
:mod:`jaxattn.figures.plots`, each only when the command or an experiment calls them.
"""

__version__ = "0.1.0"
