"""The simplified MJX guiding arena (docs/spec.md §3, paper §IV) as pure jittable step functions."""

from jaxattn.tasks.guiding.env import (
    AsyncState,
    GuidingNoise,
    GuidingParams,
    GuidingState,
    as_async,
    async_reset,
    async_step,
    async_step_with_noise,
    camera,
    decides,
    draw_noise,
    max_segments,
    observe,
    reset,
    segment_seconds,
    segment_ticks,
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
    "AsyncState",
    "as_async",
    "async_reset",
    "async_step",
    "async_step_with_noise",
    "decides",
    "max_segments",
    "segment_seconds",
    "segment_ticks",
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
