"""Benchmarks of local features: HPatches, MegaDepth-1500 and the built-in homography set.

The data path is dataset reader → :mod:`~rdn_kornia.evaluation.methods` (a kornia local feature) →
:func:`~rdn_kornia.matching.match_pair` → per-pair scores (:mod:`~rdn_kornia.evaluation.protocol`, with the
functions of :mod:`~rdn_kornia.evaluation.metrics`) → summary; :func:`evaluate_methods`
(:mod:`~rdn_kornia.evaluation.command`) writes the results and the plots.
"""

from ..matching import match_pair
from .command import PROTOCOLS, comparison_markdown, evaluate_methods, headline, output_folders, write_comparison_table
from .datasets import (
    HPATCHES_LARGE_SEQUENCES,
    HomographyPair,
    HPatchesSequences,
    MegaDepth1500,
    PosePair,
    write_builtin_benchmark,
)
from .methods import METHODS, DenseSIFTLAFDescriptor, GreyPerImage, build_feature
from .metrics import MatchingPrecision
from .plots import plot_curve_panels, plot_curves
from .protocol import (
    EvaluationResult,
    HomographyPairScores,
    PosePairScores,
    estimate_homography,
    estimate_relative_pose,
    evaluate_homography,
    evaluate_relative_pose,
    score_homography_pair,
    score_relative_pose_pair,
    summarise_homography,
    summarise_relative_pose,
)

__all__ = [
    "HPATCHES_LARGE_SEQUENCES",
    "METHODS",
    "PROTOCOLS",
    "DenseSIFTLAFDescriptor",
    "EvaluationResult",
    "GreyPerImage",
    "HPatchesSequences",
    "HomographyPair",
    "HomographyPairScores",
    "MatchingPrecision",
    "MegaDepth1500",
    "PosePair",
    "PosePairScores",
    "build_feature",
    "comparison_markdown",
    "estimate_homography",
    "estimate_relative_pose",
    "evaluate_homography",
    "evaluate_methods",
    "evaluate_relative_pose",
    "headline",
    "match_pair",
    "output_folders",
    "plot_curve_panels",
    "plot_curves",
    "score_homography_pair",
    "score_relative_pose_pair",
    "summarise_homography",
    "summarise_relative_pose",
    "write_builtin_benchmark",
    "write_comparison_table",
]
