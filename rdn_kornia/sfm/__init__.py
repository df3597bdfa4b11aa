"""Structure from motion with COLMAP's incremental mapper (pycolmap) on RDN's matches or a baseline's.

:func:`reconstruct` (``rdn-kornia sfm``) takes an image folder and writes a new output folder with a COLMAP
database, the models and a ``summary.json`` (registered images, 3D points, mean track length, mean reprojection
error, the time of each stage):

1. correspondences (:mod:`~rdn_kornia.sfm.correspondences`): RDNMatcher's sub-pixel matches of each pair merged
   into one keypoint set per image so that tracks chain (:mod:`~rdn_kornia.sfm.tracks`), or a detector-descriptor's
   features (XFeat) extracted once per image and matched pair by pair;
2. a COLMAP database written with pycolmap's ``Database`` (cameras, trivial rigs and frames, images, keypoints,
   raw matches), COLMAP's two-view geometric verification, COLMAP's incremental mapper on a random share of the
   tracks and COLMAP's point triangulator on all of them from the mapper's poses (:mod:`~rdn_kornia.sfm.colmap`).

Needs the ``sfm`` extra (``pip install rdn-kornia[sfm]``: pycolmap).

Example:
    rdn-kornia sfm --image-dir images/ --output sfm-rdn/
    rdn-kornia sfm --image-dir images/ --output sfm-xfeat/ --features xfeat
"""

from .colmap import (
    CAMERA_MODES,
    colmap_log_level,
    drop_repeated_observations,
    incremental_mapping,
    match_tracks,
    model_statistics,
    sample_tracks,
    triangulate,
    verify_matches,
    write_database,
)
from .correspondences import Correspondences, dense_correspondences, sparse_correspondences
from .reconstruct import (
    DEFAULT_MAX_EXHAUSTIVE,
    DEFAULT_MERGE_CELL,
    DENSE_TRANSITIVITY,
    SFM_BOTH_WAYS,
    SFM_MAPPING_SHARE,
    SFM_MAX_KEYPOINTS,
    SFM_MAX_RESIDUAL,
    SFM_UNCHECKED_BELOW,
    STAGES,
    exhaustive_pairs,
    read_pairs,
    reconstruct,
    summary_lines,
)
from .tracks import merge_keypoints, merge_matches, unique_matches

__all__ = [
    "CAMERA_MODES",
    "DEFAULT_MAX_EXHAUSTIVE",
    "DEFAULT_MERGE_CELL",
    "DENSE_TRANSITIVITY",
    "SFM_BOTH_WAYS",
    "SFM_MAPPING_SHARE",
    "SFM_MAX_KEYPOINTS",
    "SFM_MAX_RESIDUAL",
    "SFM_UNCHECKED_BELOW",
    "STAGES",
    "Correspondences",
    "colmap_log_level",
    "dense_correspondences",
    "drop_repeated_observations",
    "exhaustive_pairs",
    "incremental_mapping",
    "match_tracks",
    "merge_keypoints",
    "merge_matches",
    "model_statistics",
    "read_pairs",
    "reconstruct",
    "sample_tracks",
    "sparse_correspondences",
    "summary_lines",
    "triangulate",
    "unique_matches",
    "verify_matches",
    "write_database",
]
