"""Training and evaluation data: image files, the built-in photos, homography pairs, MegaDepth, data modules."""

from .builtin import BUILTIN_TRAIN, BUILTIN_VAL, builtin_images
from .datamodule import EpochSampler, HomographyDataModule, MegaDepthDataModule
from .homography import (
    HomographyPairDataset,
    homography_correspondences,
    list_images,
    photometric_augmentation,
    random_homography,
    sample_homography_pair,
    seeded_generator,
)
from .io import IMAGE_SUFFIXES, read_image, to_tensor
from .megadepth import MegaDepthPairDataset, depth_correspondences, interpolate_depth, read_depth, read_scene_list

__all__ = [
    "BUILTIN_TRAIN",
    "BUILTIN_VAL",
    "IMAGE_SUFFIXES",
    "EpochSampler",
    "HomographyDataModule",
    "HomographyPairDataset",
    "MegaDepthDataModule",
    "MegaDepthPairDataset",
    "builtin_images",
    "depth_correspondences",
    "homography_correspondences",
    "interpolate_depth",
    "list_images",
    "photometric_augmentation",
    "random_homography",
    "read_depth",
    "read_image",
    "read_scene_list",
    "sample_homography_pair",
    "seeded_generator",
    "to_tensor",
]
