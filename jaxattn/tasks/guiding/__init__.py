"""The simplified MJX guiding arena (SPEC §3, paper §IV) as pure jittable step functions."""

from jaxattn.tasks.guiding.env import (
    GuidingNoise,
    GuidingParams,
    GuidingState,
    camera,
    draw_noise,
    observe,
    reset,
    state_from_poses,
    step,
    step_with_noise,
    step_with_trace,
    ticks_per_primitive,
)
from jaxattn.tasks.guiding.guided import GuidedParams
from jaxattn.tasks.guiding.primitives import DURATIONS, N_ACTIONS, PRIMITIVES, GuideParams

OBSERVATION_NAMES = (
    "neck_yaw",
    "other_image_x",
    "other_cos",
    "other_sin",
    "cage_image_x",
    "cage_left_edge_x",
    "cage_right_edge_x",
)
OBSERVATION_SIZE = len(OBSERVATION_NAMES)

__all__ = [
    "DURATIONS",
    "N_ACTIONS",
    "OBSERVATION_NAMES",
    "OBSERVATION_SIZE",
    "PRIMITIVES",
    "GuidedParams",
    "GuideParams",
    "GuidingNoise",
    "GuidingParams",
    "GuidingState",
    "camera",
    "draw_noise",
    "observe",
    "reset",
    "state_from_poses",
    "step",
    "step_with_noise",
    "step_with_trace",
    "ticks_per_primitive",
]
