"""Matching one pair of images: the single path that the CLI, evaluation, notebooks and hloc export share."""

from __future__ import annotations

import itertools
from collections.abc import Callable
from dataclasses import dataclass

import torch
from kornia.feature import DescriptorMatcher, LocalFeatureMatcher, laf_is_filled

from .checks import check_image_layout

__all__ = ["MATCHER_MODES", "RATIO_MODES", "Matches", "Refiner", "descriptor_matcher", "match_pair"]

#: kornia ``DescriptorMatcher`` modes; the ratio-test ones take a threshold
MATCHER_MODES: tuple[str, ...] = ("mnn", "smnn", "snn", "nn")
RATIO_MODES: tuple[str, ...] = ("smnn", "snn")
DEFAULT_RATIO = 0.9

Refiner = Callable[[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor], torch.Tensor]
"""``refiner(image0 (1, C, H0, W0), image1 (1, C, H1, W1), keypoints0 (M, 2), keypoints1 (M, 2)) -> keypoints1``."""


def descriptor_matcher(mode: str = "mnn", threshold: float | None = None) -> DescriptorMatcher:
    """kornia's ``DescriptorMatcher``, refusing a ratio threshold where the mode has none.

    Args:
        mode: one of :data:`MATCHER_MODES`.
        threshold: the ratio threshold of ``smnn`` / ``snn`` (default 0.9); must be ``None`` for ``mnn`` / ``nn``.

    Example:
        >>> descriptor_matcher("smnn", 0.8).th
        0.8
    """
    if mode not in MATCHER_MODES:
        raise ValueError(f"matcher must be one of {', '.join(MATCHER_MODES)}, got {mode!r}")
    if mode not in RATIO_MODES:
        if threshold is not None:
            raise ValueError(f"matcher {mode!r} has no ratio threshold (got {threshold}); use smnn or snn for one")
        return DescriptorMatcher(mode)
    threshold = DEFAULT_RATIO if threshold is None else float(threshold)
    if not 0.0 < threshold <= 1.0:
        raise ValueError(f"the ratio threshold of {mode!r} must be in (0, 1], got {threshold}")
    return DescriptorMatcher(mode, threshold)


@dataclass(frozen=True)
class Matches:
    """The matches of one pair and the keypoint counts they came from, on the CPU.

    Attributes:
        points0: image-0 keypoints of the matches :math:`(M, 2)`, float32.
        points1: image-1 keypoints of the matches :math:`(M, 2)`, float32.
        num_keypoints0: keypoints detected in image 0 (padding excluded).
        num_keypoints1: keypoints detected in image 1.
    """

    points0: torch.Tensor
    points1: torch.Tensor
    num_keypoints0: int
    num_keypoints1: int


@torch.inference_mode()
def match_pair(
    matcher: LocalFeatureMatcher | torch.nn.Module,
    image0: torch.Tensor,
    image1: torch.Tensor,
    refiner: Refiner | None = None,
) -> Matches:
    """Detect, describe and match two images with a kornia ``LocalFeatureMatcher``, optionally refined.

    Args:
        matcher: ``LocalFeatureMatcher(feature, DescriptorMatcher(...))``, or a pair matcher with its call signature
            and a ``num_keypoints(image)`` method (:class:`~rdn_kornia.matcher.RDNMatcher`).
        image0: :math:`(1, C, H_0, W_0)` in [0, 1], on any device (moved to the matcher's).
        image1: :math:`(1, C, H_1, W_1)` in [0, 1].
        refiner: moves the image-1 keypoints of the matches, e.g. :class:`~rdn_kornia.refinement.GridMatchRefiner`.

    Example:
        >>> from rdn_kornia import RDNFeature
        >>> matcher = LocalFeatureMatcher(RDNFeature(mchan=1).eval(), descriptor_matcher("mnn"))
        >>> matches = match_pair(matcher, torch.rand(1, 3, 32, 32), torch.rand(1, 3, 32, 32))
        >>> matches.num_keypoints0, matches.points0.shape[-1]
        (64, 2)
    """
    for name, image in (("image0", image0), ("image1", image1)):
        check_image_layout(image, name)  # the matcher reads the pixels and checks them
        if image.shape[0] != 1:
            raise ValueError(f"{name} must hold one image (1, C, H, W), got {tuple(image.shape)}")
    device = next(itertools.chain(matcher.parameters(), matcher.buffers()), torch.empty(0)).device
    image0, image1 = image0.to(device), image1.to(device)
    if isinstance(matcher, LocalFeatureMatcher):
        features0, features1 = matcher.extract_features(image0), matcher.extract_features(image1)
        output = matcher(
            {
                "image0": image0,
                "image1": image1,
                "lafs0": features0["lafs"],
                "descriptors0": features0["descriptors"],
                "lafs1": features1["lafs"],
                "descriptors1": features1["descriptors"],
            }
        )
        counts = int(laf_is_filled(features0["lafs"]).sum()), int(laf_is_filled(features1["lafs"]).sum())
    else:  # a pair matcher with LocalFeatureMatcher's call signature, e.g. RDNMatcher
        output = matcher({"image0": image0, "image1": image1})
        counts = matcher.num_keypoints(image0), matcher.num_keypoints(image1)
    points1 = output["keypoints1"]
    if refiner is not None:
        points1 = refiner(image0, image1, output["keypoints0"], points1)
    return Matches(output["keypoints0"].float().cpu(), points1.float().cpu(), *counts)
