"""Two small tools of the ``rdn-kornia`` command: ``demo`` (a built-in photo and a warped copy) and ``match``."""

from __future__ import annotations

import argparse
from pathlib import Path

import torch
from kornia.feature import DescriptorMatcher, LocalFeatureMatcher
from kornia.geometry import transform_points
from kornia.geometry.ransac import RANSAC

from .data import BUILTIN_VAL, builtin_images, read_image, sample_homography_pair, seeded_generator
from .evaluation.plots import plot_matches
from .evaluation.protocol import CORRECT_THRESHOLD, MatchExample
from .export import resize_max_side
from .feature import GRID_STRIDE, MAX_KEYPOINTS, RDNFeature
from .matching import match_pair

__all__ = ["add_demo_arguments", "add_match_arguments", "run_demo", "run_match"]


def _add_common(parser: argparse.ArgumentParser, default_output: str) -> None:
    parser.add_argument("--weights", help="an RDN checkpoint (.ckpt of a fit, or an exported .pt); default: shipped")
    parser.add_argument("--stride", type=int, default=GRID_STRIDE, help="grid spacing in pixels")
    parser.add_argument("--max-keypoints", type=int, default=MAX_KEYPOINTS, help="widen the grid above this")
    parser.add_argument("--matcher", choices=("mnn", "smnn"), default="mnn")
    parser.add_argument("--threshold", type=float, default=0.9, help="ratio threshold of smnn")
    parser.add_argument("--output", default=default_output, help="PNG of the matches")
    parser.add_argument("--overwrite", action="store_true", help="replace an existing --output")


def add_demo_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--photo", choices=BUILTIN_VAL, default="coffee", help="a built-in validation photo")
    parser.add_argument("--crop-size", type=int, default=320)
    parser.add_argument("--seed", type=int, default=0, help="seed of the random homography and photometric change")
    _add_common(parser, "matches.png")


def add_match_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("image0")
    parser.add_argument("image1")
    parser.add_argument("--max-size", type=int, default=1024, help="resize so the long side is at most this")
    _add_common(parser, "matches.png")


def _matcher(args: argparse.Namespace) -> LocalFeatureMatcher:
    feature = RDNFeature.from_pretrained(args.weights, stride=args.stride, max_keypoints=args.max_keypoints)
    threshold = args.threshold if args.matcher == "smnn" else 0.8
    return LocalFeatureMatcher(feature, DescriptorMatcher(args.matcher, threshold))


def _output(args: argparse.Namespace) -> Path:
    output = Path(args.output)
    if output.exists() and not args.overwrite:
        raise FileExistsError(f"{output} exists; pass --overwrite to replace it")
    output.parent.mkdir(parents=True, exist_ok=True)
    return output


def run_demo(args: argparse.Namespace) -> int:
    """Match a built-in photo with a randomly warped, re-lit copy; count matches correct within 3 px."""
    output = _output(args)
    photo = dict(builtin_images("val"))[args.photo]
    image0, image1, H_0to1 = sample_homography_pair(photo, args.crop_size, seeded_generator(args.seed), True)
    matches = match_pair(_matcher(args), image0[None], image1[None])
    errors = (transform_points(H_0to1[None], matches.points0[None])[0] - matches.points1).norm(dim=-1)
    correct = errors <= CORRECT_THRESHOLD
    print(
        f"{args.photo}: {matches.num_keypoints0} / {matches.num_keypoints1} keypoints, {len(correct)} matches, "
        f"{int(correct.sum())} correct within {CORRECT_THRESHOLD:g} px "
        f"({float(correct.float().mean()) if len(correct) else 0.0:.1%})"
    )
    name = f"{args.photo} (homography, seed {args.seed})"
    plot_matches([MatchExample(name, image0, image1, matches.points0, matches.points1, correct)], output)
    print(f"wrote {output}")
    return 0


def run_match(args: argparse.Namespace) -> int:
    """Match two image files; RANSAC (fundamental matrix, 1 px) keeps the geometrically consistent matches."""
    output = _output(args)
    image0, image1 = (resize_max_side(read_image(path), args.max_size) for path in (args.image0, args.image1))
    matches = match_pair(_matcher(args), image0[None], image1[None])
    inliers = torch.zeros(len(matches.points0), dtype=torch.bool)
    if len(matches.points0) >= 8:
        _, inliers = RANSAC("fundamental", inl_th=1.0, seed=0)(matches.points0.double(), matches.points1.double())
    print(
        f"{matches.num_keypoints0} / {matches.num_keypoints1} keypoints, {len(inliers)} matches, "
        f"{int(inliers.sum())} RANSAC inliers (green; rejected red)"
    )
    example = MatchExample(
        f"{Path(args.image0).name} - {Path(args.image1).name}",
        image0,
        image1,
        matches.points0,
        matches.points1,
        inliers,
    )
    plot_matches([example], output)
    print(f"wrote {output}")
    return 0
