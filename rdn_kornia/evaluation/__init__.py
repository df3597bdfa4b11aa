"""Benchmarks of local features: HPatches, MegaDepth-1500 and the built-in homography set, with torchmetrics metrics.

The data path is dataset reader → :mod:`~rdn_kornia.evaluation.methods` (a kornia local feature) → kornia matcher
and geometry (:mod:`~rdn_kornia.evaluation.protocol`) → :mod:`~rdn_kornia.evaluation.metrics`; the ``evaluate``
command (:mod:`~rdn_kornia.evaluation.command`) writes the results and the plots.
"""

from ..matching import match_pair
from .command import add_evaluate_arguments, run_evaluate, write_comparison_table
from .datasets import (
    HPATCHES_LARGE_SEQUENCES,
    HomographyPair,
    HPatchesSequences,
    MegaDepth1500,
    PosePair,
    write_builtin_benchmark,
)
from .methods import METHODS, DenseSIFTLAFDescriptor, GreyPerImage, build_feature
from .metrics import (
    FlatRegionCorrectMatches,
    HomographyAccuracy,
    MatchCoverage,
    MatchingPrecision,
    MeanMatchingAccuracy,
    RelativePoseAUC,
)
from .plots import plot_curves, plot_matches
from .protocol import (
    EvaluationResult,
    estimate_homography,
    estimate_relative_pose,
    evaluate_homography,
    evaluate_relative_pose,
)

__all__ = [
    "HPATCHES_LARGE_SEQUENCES",
    "METHODS",
    "DenseSIFTLAFDescriptor",
    "EvaluationResult",
    "FlatRegionCorrectMatches",
    "GreyPerImage",
    "HPatchesSequences",
    "HomographyAccuracy",
    "HomographyPair",
    "MatchCoverage",
    "MatchingPrecision",
    "MeanMatchingAccuracy",
    "MegaDepth1500",
    "PosePair",
    "RelativePoseAUC",
    "add_evaluate_arguments",
    "build_feature",
    "estimate_homography",
    "estimate_relative_pose",
    "evaluate_homography",
    "evaluate_relative_pose",
    "match_pair",
    "plot_curves",
    "plot_matches",
    "run_evaluate",
    "write_builtin_benchmark",
    "write_comparison_table",
]
