"""Training and evaluation data: the built-in photos, homography pairs, MegaDepth, data modules."""

import importlib

from .builtin import BUILTIN_TRAIN, BUILTIN_VAL, builtin_images
from .homography import (
    HomographyPairDataset,
    homography_correspondences,
    list_images,
    photometric_augmentation,
    random_homography,
    sample_homography_pair,
    seeded_generator,
)
from .megadepth import MegaDepthPairDataset, depth_correspondences, interpolate_depth, read_depth, read_scene_list
from .scene_info import read_scene_info

__all__ = [
    "BUILTIN_TRAIN",
    "BUILTIN_VAL",
    "EpochSampler",
    "HomographyDataModule",
    "HomographyPairDataset",
    "MegaDepthDataModule",
    "MegaDepthPairDataset",
    "MixedDataModule",
    "builtin_images",
    "depth_correspondences",
    "homography_correspondences",
    "interpolate_depth",
    "list_images",
    "photometric_augmentation",
    "random_homography",
    "read_depth",
    "read_scene_info",
    "read_scene_list",
    "sample_homography_pair",
    "seeded_generator",
]

# the data modules need Lightning (the "train" extra): imported on first use, so evaluation and the demo do not
_LIGHTNING = {"EpochSampler", "HomographyDataModule", "MegaDepthDataModule", "MixedDataModule"}


def __getattr__(name: str) -> object:
    if name in _LIGHTNING:
        return getattr(importlib.import_module(".datamodule", __name__), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
