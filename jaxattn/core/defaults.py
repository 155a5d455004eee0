"""The defaults of docs/spec.md, each defined once and without JAX: the task and learner code
(:class:`jaxattn.tasks.capture.CaptureParams`, :class:`~jaxattn.tasks.capture.CaptureTask`,
:func:`jaxattn.core.learners.presets`) and the experiment configs (:mod:`jaxattn.app.config`, which
the command line parses before JAX is imported) take their values from here."""

# -- the learners (docs/spec.md §1) -------------------------------------------------------------
ALPHA = 0.08  # alpha_k, every layer's learning rate (paper)
LAM = 1.0  # lambda_k, every layer's weight in the total value (paper)
BIAS = 0.007  # b, optimistic action selection (paper)
EPSILON = 0.1  # epsilon-greedy exploration (chosen)
GAMMA = 1.0  # discount (chosen)

# -- the capture task (docs/spec.md §2, §2.1) ---------------------------------------------------
# traced parameters: CaptureParams, sweepable
CAPTURE_PARAMS = {
    "robot_radius": 0.1,  # R [m] (paper)
    "move": 0.2,  # Delta [m], the robot's horizontal move per action (paper)
    "u0": 0.2,  # |u| [m], mean of the agent's move (paper)
    "sigma2": 0.15,  # sigma^2 [m^2], variance of the agent's move (paper)
    "flip_every": 1,  # n: the sign of u flips every n steps, random phase (paper: 1)
    "random_start_sign": True,  # the sign of u at a trial's start is +-1 at random (chosen)
}
# static configuration: CaptureTask, its geometry and meshes
CAPTURE_TASK = {
    "start_gap": 1.0,  # [m] the agent starts this far above the robot's centre (paper)
    "speed": 0.2,  # v [m/s] (paper)
    "dt": 0.2,  # [s] between decisions (paper)
    "dx_range": (-1.05, 1.05),  # [m] (chosen; the clipped edges are the limit of sight)
    "dx_cells": 21,  # (chosen)
    "dy_cells": 25,  # (chosen: one a step)
    "ydot_range": (-3.0, 3.0),  # [m/s] (chosen)
    "ydot_cells": 6,  # (chosen)
}

# -- the guiding task (docs/spec.md §3) ---------------------------------------------------------
# GuidingParams (jaxattn.tasks.guiding.env), GuidingTask and its mesh (jaxattn.tasks.guiding.task)
# and the experiment's GuidingConfig take these
GUIDING_TIME_LIMIT = 30.0  # s of simulated time per episode (chosen by the guiding study)
# bins over [0, 1] of the 7 Table II features, in Table II's order; each feature that can go
# undetected also gets a bin of its own for "not detected" (chosen by the guiding study: coarse,
# so the tables can be learned from a few hundred episodes)
GUIDING_FEATURE_BINS = {
    "neck_yaw": 1,
    "other_image_x": 3,
    "other_cos": 1,
    "other_sin": 1,
    "cage_image_x": 3,
    "cage_left_edge_x": 1,
    "cage_right_edge_x": 1,
}
GUIDING_YDOT_BINS = 3  # bins of the estimator's prediction over [0, 1] (chosen)
GUIDING_REWARDS = {  # (paper)
    "reward_overlap": 0.1,  # the guided robot and the cage overlap in the image
    "reward_toward": 1.0,  # from an overlap, the guiding robot moves toward the guided one
    "reward_success": 10.0,  # the guided robot is in the cage, and seen there
}

# -- runs (docs/spec.md §2) ---------------------------------------------------------------------
SETS = 100  # independent sets a figure (paper)
TRIALS = 20_000  # trials a set (paper)
DEPTH_SETS = 20  # jaxattn reproduce depth: sets of each grid point (chosen)
DEPTH_TRIALS = 20_000  # and trials (chosen)
# jaxattn reproduce tuning: tuning sets (and as many held-out sets) x trials of each grid point
# (chosen: what fits about 15 minutes on the 2-core CPU with the bracketed grid and the greedy
# evaluation; docs/results/tuning.md)
TUNING_SETS = 24
TUNING_TRIALS = 20_000
