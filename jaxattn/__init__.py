"""jaxattn: attentive-depth switching learners and tasks in JAX.

The package's folders are its layers (docs/design.md, "Layers"): :mod:`jaxattn.core` (meshes,
learners, the algorithm, draws, analysis), :mod:`jaxattn.tasks`, :mod:`jaxattn.trainer` (the
batched trainer), :mod:`jaxattn.files` (a run's folder), :mod:`jaxattn.figures` and
:mod:`jaxattn.app` (configs, the experiments' registry, the command line). The library is pure:
it never prints, plots or touches files unless asked.

Importing it caps XLA's x86-64 CPU code generation at one instruction set and pins the BLAS
kernels jaxlib's CPU linear algebra uses, so that a run's numbers are the same on every such
CPU (:mod:`jaxattn.trainer.host`).
"""

from jaxattn.trainer.host import pin_cpu_isa as _pin_cpu_isa
from jaxattn.trainer.host import pin_openblas_core as _pin_openblas_core

__version__ = "0.1.0"

_pin_cpu_isa()
_pin_openblas_core()
