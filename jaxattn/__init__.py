"""jaxattn: attentive-depth switching learners and tasks in JAX.

The library is pure: it never prints, plots or touches files unless asked. Figures, progress
bars and result files live in :mod:`jaxattn.cli` and ``experiments/``.
"""

__version__ = "0.1.0"
