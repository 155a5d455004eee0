"""The learners' default parameters (docs/spec.md §1), defined once and without JAX, so that
:func:`jaxattn.learners.presets` and the experiment configs (:class:`jaxattn.config.LearnerConfig`,
which the command line parses before JAX is imported) take the same values."""

ALPHA = 0.08  # alpha_k, every layer's learning rate (paper)
LAM = 1.0  # lambda_k, every layer's weight in the total value (paper)
BIAS = 0.007  # b, optimistic action selection (paper)
EPSILON = 0.1  # epsilon-greedy exploration (chosen)
GAMMA = 1.0  # discount (chosen)
