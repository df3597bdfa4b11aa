"""RDNMatcher and its stages: coarse block matching, guided window matching, sub-pixel refinement and the
neighbours' check, under one :class:`MatcherConfig`."""

from .check import MIN_SUPPORT, SUPPORT_GATE, NeighbourCheck, affine_residuals
from .coarse import CoarseMatcher
from .config import MatcherConfig
from .guided import GUIDANCE, MAX_ZOOM, GuidedMatcher
from .pipeline import MATCHER_MAX_KEYPOINTS, MIN_SHRUNK_SIDE, GridDescription, RDNMatcher
from .subpixel import SubpixelRefiner

__all__ = [
    "GUIDANCE",
    "MATCHER_MAX_KEYPOINTS",
    "MIN_SHRUNK_SIDE",
    "MAX_ZOOM",
    "MIN_SUPPORT",
    "SUPPORT_GATE",
    "CoarseMatcher",
    "GridDescription",
    "GuidedMatcher",
    "MatcherConfig",
    "NeighbourCheck",
    "RDNMatcher",
    "SubpixelRefiner",
    "affine_residuals",
]
