"""Redundant visual TCP fusion (P-II, P-IV; docs/methods.md §2–5).  Pure: numpy/scipy, no I/O."""

from core.fusion.equations import fused_variance, gma_filter, inverse_variance_weights, smoothing_step, window_length
from core.fusion.fusion import STATES, FusionOutput, PoseFusion
from core.fusion.params import (
    ORIENTATION_MODES,
    PAPER,
    SO3,
    VARIABLES,
    FusionParams,
    FusionSource,
    Prefilter,
    chi2_3_quantile,
)
from core.fusion.replay import FusedRun, Trajectory, fuse_trajectories
from core.fusion.rotations import quat_average, quat_average2
from core.fusion.window import SlidingSums, StampedWindow, sample_variance

__all__ = [
    "PoseFusion",
    "FusionOutput",
    "FusionParams",
    "FusionSource",
    "Prefilter",
    "STATES",
    "PAPER",
    "SO3",
    "ORIENTATION_MODES",
    "VARIABLES",
    "inverse_variance_weights",
    "fused_variance",
    "window_length",
    "gma_filter",
    "smoothing_step",
    "quat_average",
    "quat_average2",
    "SlidingSums",
    "StampedWindow",
    "sample_variance",
    "chi2_3_quantile",
    "Trajectory",
    "FusedRun",
    "fuse_trajectories",
]
