"""Two small applications of the library: ``demo`` (a built-in photo and a warped copy) and ``match`` (two files).

Both take ready-made kornia matchers and write one PNG; the ``rdn-kornia`` command builds the matchers from its
options. ``match`` refuses, from the files' headers and before decoding them, a pair whose matching would need more
memory than the system has available (:func:`match_memory`, :func:`~rdn_kornia.memory.available_memory`).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from pathlib import Path

import torch
from kornia.feature import LocalFeatureMatcher
from kornia.geometry import transform_points
from kornia.geometry.ransac import RANSAC

from .files import refuse_existing
from .image import image_size, max_side_size, read_image
from .matching import match_pair
from .memory import available_memory
from .viz import MatchExample, draw_matches

__all__ = ["demo", "match_files", "match_memory"]

#: bytes per pixel of an image as PIL decodes it (4-byte pixels) plus the array read from it, and as a float32 RGB batch
_DECODED_BYTES, _BATCH_BYTES = 4 + 4, 3 * 4
#: the heap grows to about twice the live images: the command keeps freed memory for reuse
_HEAP_MARGIN = 2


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
    from .data import builtin_images, sample_homography_pair, seeded_generator  # the built-in photos: scikit-image
    from .evaluation.protocol import CORRECT_THRESHOLD

    output = refuse_existing(output, overwrite)
    photos = dict(builtin_images("val"))
    if photo not in photos:
        raise ValueError(f"photo must be one of the validation photos {', '.join(photos)}, got {photo!r}")
    image0, image1, H_0to1 = sample_homography_pair(photos[photo], crop_size, seeded_generator(seed), True)
    image0, image1 = image0[None], image1[None]
    lines, examples = [], []
    for label, matcher in matchers.items():
        _check_grid(matcher, image1, f"the crop of {photo!r}")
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
    title = f"{photo!r} and a random warp of it: green within {CORRECT_THRESHOLD:g} px of the true homography, red not"
    draw_matches(examples, output, title=title)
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

    Raises:
        ValueError: :func:`match_memory` of the pair exceeds :func:`~rdn_kornia.memory.available_memory` (checked
            from the headers, before decoding; the message names the images, their sizes and a ``--max-size`` that
            fits), the matcher's grid has no point on an image (a ``--stride`` wider than the image), or an image
            cannot be read.
    """
    output = refuse_existing(output, overwrite)
    _refuse_unaffordable(matcher, Path(path0), Path(path1), max_size)
    image0, image1 = read_image(path0, max_size), read_image(path1, max_size)
    for path, image in ((path0, image0), (path1, image1)):
        _check_grid(matcher, image, f"image {path}")
    matches = match_pair(matcher, image0, image1)
    inliers = torch.zeros(len(matches.points0), dtype=torch.bool)
    if len(matches.points0) >= 8:
        _, inliers = RANSAC("fundamental", inl_th=1.0, seed=0)(matches.points0.double(), matches.points1.double())
    name = f"{Path(path0).name} - {Path(path1).name}"
    example = MatchExample(name, image0, image1, matches.points0, matches.points1, inliers)
    title = "green: consistent with RANSAC's fundamental matrix (1 px), red: rejected"
    draw_matches([example], output, title=title, verdict="RANSAC inliers")
    return (
        f"{matches.num_keypoints0} / {matches.num_keypoints1} keypoints, {len(inliers)} matches, "
        f"{int(inliers.sum())} RANSAC inliers (green; rejected red)"
    )


def match_memory(
    size0: tuple[int, int], size1: tuple[int, int], max_size: int | None, matcher: torch.nn.Module | None = None
) -> int:
    """About the most memory in bytes that :func:`match_files` holds for two image files of ``(W, H)`` ``size0`` and
    ``size1`` shrunk to ``max_size`` (``None``: whole), matching them with ``matcher``.

    It counts each file decoded at full size (PIL's 4-byte pixels and the array read from them) and as the float32
    RGB batch it is matched as, twice over (the command keeps freed memory for reuse,
    :func:`~rdn_kornia.memory.keep_freed_memory`), and where ``matcher`` runs on the CPU and estimates its own, its
    :meth:`~rdn_kornia.matcher.RDNMatcher.peak_memory` of the pair as matched (on a GPU that lies in the GPU's
    memory).

    Example:
        >>> from rdn_kornia import RDNFeature, RDNMatcher
        >>> matcher = RDNMatcher(RDNFeature(mchan=1).eval())
        >>> match_memory((640, 480), (640, 480), None, matcher) < 2**30
        True
        >>> whole = match_memory((4000, 3000), (4000, 3000), None, matcher)
        >>> whole > 10 * match_memory((4000, 3000), (4000, 3000), 1024, matcher)
        True
    """
    files, matched = 0, []
    for width, height in (size0, size1):
        matched.append(max_side_size(height, width, max_size))  # (H, W) as matched
        files += _DECODED_BYTES * width * height + _BATCH_BYTES * math.prod(matched[-1])
    estimate = getattr(matcher, "peak_memory", None)
    on_cpu = matcher is not None and all(parameter.device.type == "cpu" for parameter in matcher.parameters())
    return _HEAP_MARGIN * files + (estimate(*matched) if estimate is not None and on_cpu else 0)


def _refuse_unaffordable(matcher: torch.nn.Module, path0: Path, path1: Path, max_size: int | None) -> None:
    """Raise ``ValueError`` when :func:`match_memory` of the files exceeds
    :func:`~rdn_kornia.memory.available_memory`, naming the images, their sizes and the largest power-of-two
    ``--max-size`` that fits (from the headers only)."""
    sizes = image_size(path0), image_size(path1)
    needed, available = match_memory(*sizes, max_size, matcher), available_memory()
    if needed <= available:
        return
    fitting = [2**k for k in range(14, 7, -1) if match_memory(*sizes, 2**k, matcher) <= available]
    advice = f"pass --max-size {fitting[0]} or less" if fitting else "not even --max-size 256 fits: free some memory"
    images = " and ".join(f"{path} ({width} x {height} px)" for path, (width, height) in zip((path0, path1), sizes))
    raise ValueError(
        f"matching {images} at --max-size {max_size or 0} needs about {needed / 2**30:.1f} GiB, more than the "
        f"{available / 2**30:.1f} GiB available: {advice}"
    )


def _check_grid(matcher: torch.nn.Module, image: torch.Tensor, name: str) -> None:
    """Refuse an image on which the matcher's keypoint grid (``--stride``) has no point, naming both."""
    num_keypoints = getattr(matcher, "num_keypoints", None)
    if num_keypoints is not None and num_keypoints(image) == 0:
        height, width = image.shape[-2:]
        raise ValueError(
            f"--stride is wider than {name} ({width} x {height} px as matched): no grid point lies on it; give a "
            f"--stride of at most {min(height, width)}"
        )
