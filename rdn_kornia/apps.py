"""Two small applications of the library: ``demo`` (a built-in photo and a warped copy) and ``match`` (two files).

Both take ready-made kornia matchers and write one PNG; the ``rdn-kornia`` command builds the matchers from its
options.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

import torch
from kornia.feature import LocalFeatureMatcher
from kornia.geometry import transform_points
from kornia.geometry.ransac import RANSAC

from .data import builtin_images, sample_homography_pair, seeded_generator
from .evaluation.plots import plot_matches
from .evaluation.protocol import CORRECT_THRESHOLD, MatchExample
from .files import refuse_existing
from .image import read_image
from .matching import match_pair

__all__ = ["demo", "match_files"]


def demo(
    matchers: Mapping[str, LocalFeatureMatcher],
    output: str | Path,
    photo: str = "coffee",
    crop_size: int = 320,
    seed: int = 0,
    overwrite: bool = False,
) -> list[str]:
    """Match a built-in validation photo with a randomly warped, re-lit copy, one picture row per matcher.

    Matches within :data:`~rdn_kornia.evaluation.protocol.CORRECT_THRESHOLD` pixels of the true homography are
    drawn green, the others red.

    Args:
        matchers: row label (e.g. ``"shipped weights"``) → matcher.
        output: the PNG to write (refused if it exists, unless ``overwrite``).
        photo: one of :data:`~rdn_kornia.data.BUILTIN_VAL`.
        crop_size: the side of the pair's images.
        seed: the seed of the homography and photometric change.

    Returns:
        one line per matcher: keypoints, matches, correct matches.
    """
    output = refuse_existing(output, overwrite)
    photos = dict(builtin_images("val"))
    if photo not in photos:
        raise ValueError(f"photo must be one of the validation photos {', '.join(photos)}, got {photo!r}")
    image0, image1, H_0to1 = sample_homography_pair(photos[photo], crop_size, seeded_generator(seed), True)
    image0, image1 = image0[None], image1[None]
    lines, examples = [], []
    for label, matcher in matchers.items():
        matches = match_pair(matcher, image0, image1)
        errors = (transform_points(H_0to1[None], matches.points0[None])[0] - matches.points1).norm(dim=-1)
        correct = errors <= CORRECT_THRESHOLD
        share = float(correct.float().mean()) if len(correct) else 0.0
        lines.append(
            f"{label}: {matches.num_keypoints0} / {matches.num_keypoints1} keypoints, {len(correct)} matches, "
            f"{int(correct.sum())} correct within {CORRECT_THRESHOLD:g} px ({share:.1%})"
        )
        name = f"{label}: {photo}, homography seed {seed}"
        examples.append(MatchExample(name, image0, image1, matches.points0, matches.points1, correct))
    plot_matches(examples, output)
    return lines


def match_files(
    matcher: LocalFeatureMatcher,
    path0: str | Path,
    path1: str | Path,
    output: str | Path,
    max_size: int | None = 1024,
    overwrite: bool = False,
) -> str:
    """Match two image files and draw the matches; RANSAC (fundamental matrix, 1 px) marks the consistent ones.

    Args:
        matcher: the kornia matcher.
        path0, path1: the image files.
        output: the PNG to write (refused if it exists, unless ``overwrite``).
        max_size: shrink images whose long side is longer than this; ``None`` keeps them.

    Returns:
        one line: keypoints, matches, RANSAC inliers.
    """
    output = refuse_existing(output, overwrite)
    image0, image1 = read_image(path0, max_size), read_image(path1, max_size)
    matches = match_pair(matcher, image0, image1)
    inliers = torch.zeros(len(matches.points0), dtype=torch.bool)
    if len(matches.points0) >= 8:
        _, inliers = RANSAC("fundamental", inl_th=1.0, seed=0)(matches.points0.double(), matches.points1.double())
    name = f"{Path(path0).name} - {Path(path1).name}"
    plot_matches([MatchExample(name, image0, image1, matches.points0, matches.points1, inliers)], output)
    return (
        f"{matches.num_keypoints0} / {matches.num_keypoints1} keypoints, {len(inliers)} matches, "
        f"{int(inliers.sum())} RANSAC inliers (green; rejected red)"
    )
