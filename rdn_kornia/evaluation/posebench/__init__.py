"""A real-3D relative-pose benchmark: public multi-view photo sets, COLMAP pseudo ground truth from pooled features.

The data path is source list (:mod:`~rdn_kornia.evaluation.posebench.sources`: repositories, scenes, split) →
pooled reconstructions (:mod:`~rdn_kornia.sfm.pooled`) → pairs and ground-truth quality
(:mod:`~rdn_kornia.evaluation.posebench.groundtruth`) → LoFTR's MegaDepth-1500 layout
(:mod:`~rdn_kornia.evaluation.posebench.build`), which ``rdn-kornia evaluate --dataset megadepth1500`` reads.

Needs the ``sfm`` extra (pycolmap) and ``git`` where the sources are git directories.

Example:
    rdn-kornia posebench --repos data/posebench/repos --output data/posebench/benchmark
    rdn-kornia evaluate --dataset megadepth1500 --root data/posebench/benchmark \\
        --scene-info data/posebench/benchmark/scene_info/validation --method rdn xfeat --output out/posebench-val
"""

from .build import SIFT, build_posebench, scene_line, write_scene_info
from .groundtruth import (
    PairCovisibility,
    PairSelection,
    align_similarity,
    covisibility,
    model_poses,
    pose_agreement,
    select_pairs,
    value_spread,
)
from .sources import (
    POSEBENCH_SOURCES,
    SPLITS,
    git_blob_id,
    load_posebench_sources,
    prepare_scene_images,
    read_reference_poses,
    read_source_file,
)

__all__ = [
    "POSEBENCH_SOURCES",
    "SIFT",
    "SPLITS",
    "PairCovisibility",
    "PairSelection",
    "align_similarity",
    "build_posebench",
    "covisibility",
    "git_blob_id",
    "load_posebench_sources",
    "model_poses",
    "pose_agreement",
    "prepare_scene_images",
    "read_reference_poses",
    "read_source_file",
    "scene_line",
    "select_pairs",
    "value_spread",
    "write_scene_info",
]
