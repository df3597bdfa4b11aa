"""RDNMatcher's options, in one place: each stage reads its own, the command line makes one option of each, and the
hloc export stores and compares them."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any

from ..matching import MATCHER_MODES, descriptor_matcher

__all__ = ["MatcherConfig"]


def _option(default: Any, help: str, stored: bool = True) -> Any:
    """A field with its command-line help; ``stored=False`` for options that do not change the matches."""
    return field(default=default, metadata={"help": help, "stored": stored})


@dataclass(frozen=True)
class MatcherConfig:
    """The options of :class:`~rdn_kornia.matcher.RDNMatcher`, stage by stage, checked when built.

    Example:
        >>> MatcherConfig(max_residual=None).settings()["max_residual"] is None
        True
        >>> MatcherConfig(cell=0)
        Traceback (most recent call last):
        ...
        ValueError: RDNMatcher cell must be >= 1, got 0
    """

    # coarse: blocks of grid points matched exhaustively
    matcher: str = _option("mnn", f"the coarse stage's kornia DescriptorMatcher mode ({', '.join(MATCHER_MODES)})")
    threshold: float | None = _option(None, "ratio threshold of smnn / snn (default 0.9)")
    cell: int = _option(4, "the side of a coarse block, in grid points")
    # guided: each block's grid points matched in the window where its similarity lands
    radius: int = _option(3, "the margin of the guided window around where a block lands, in grid points")
    neighbours: int = _option(16, "the nearest coarse matches a block's similarity is fitted to (1: a translation)")
    # refined: the image-1 points moved to sub-pixel positions
    refine: bool = _option(True, "refine the image-1 keypoints to sub-pixel positions (else they stay on the grid)")
    refine_radius: int | None = _option(
        None,
        "the pixel window after the grid parabola, half-side in pixels (0: none; 1: more precise, slower, FEN at every "
        "pixel of image 1; default: 0 on a stride-4 grid, 1 on wider ones)",
    )
    # filters and the neighbours' check
    max_distance: float | None = _option(
        None, "drop matches of a larger descriptor distance sqrt(2 - 2 cos) (default: keep all; more precise, fewer)"
    )
    max_residual: float | None = _option(
        1.0,
        "keep a refined match within this many pixels of the affine fit to its neighbours' matches (on a stride-4 "
        "grid, more on wider ones; none: keep all)",
    )
    consistency_radius: int = _option(3, "the half-side, in grid points, of the neighbourhood of that affine fit")
    unchecked_below: int | None = _option(
        250,
        "where the check keeps fewer of a pair's matches than this, the pair keeps them all unchecked: too sparse to "
        "verify by their neighbours, as across depth edges and wide baselines, they are left to RANSAC (none: the "
        "check always applies)",
    )
    # across scales: each image shrunk, matched against the other at full size
    cross_scale: float | None = _option(
        0.5,
        "also match each image shrunk by this factor against the other at full size and join the matches, where the "
        "pair at full size keeps few (see cross_scale_below; for strong changes of scale, as in forward motion; "
        "none: one size)",
    )
    cross_scale_below: float | None = _option(
        0.1,
        "match across scales only where the pair at full size keeps fewer matches than this share of image 0's grid "
        "points (both images' with both_ways; none: every pair)",
    )
    # both directions: image 1's grid matched into image 0 as well
    both_ways: bool = _option(
        False,
        "also match image 1's grid into image 0 and join both directions' matches (twice the matching; more matches "
        "where the motion is not locally affine)",
    )
    # the confidence: blank and near-blank images carry no evidence, however alike their descriptors
    full_contrast: float | None = _option(
        0.25,
        "the image contrast (its largest channel range, max - min of [0, 1] values) from which a pair's matches keep "
        "confidence 1 - distance; below it, confidence times the lower contrast / this, and no matches where an image "
        "is uniform (none: 1 - distance at any contrast)",
    )
    chunk_size: int = _option(
        64,
        "blocks matched, and matches refined, at once (bounds the memory; windows of 64 blocks stay in cache)",
        stored=False,
    )

    def __post_init__(self) -> None:
        descriptor_matcher(self.matcher, self.threshold)  # refuses an unknown mode or a threshold it cannot take
        for name, low in (("cell", 1), ("radius", 0), ("neighbours", 1), ("consistency_radius", 1), ("chunk_size", 1)):
            if getattr(self, name) < low:
                raise ValueError(f"RDNMatcher {name} must be >= {low}, got {getattr(self, name)}")
        if self.refine_radius is not None and self.refine_radius < 0:
            raise ValueError(f"RDNMatcher refine_radius must be >= 0 or None, got {self.refine_radius}")
        if self.max_distance is not None and not 0 < self.max_distance <= 2:
            distance = self.max_distance
            raise ValueError(f"RDNMatcher max_distance must be in (0, 2] (unit descriptors) or None, got {distance}")
        if self.max_residual is not None and not self.max_residual > 0:
            raise ValueError(f"RDNMatcher max_residual must be > 0 pixels or None: {self.max_residual}")
        if self.unchecked_below is not None and self.unchecked_below < 0:
            raise ValueError(f"RDNMatcher unchecked_below must be >= 0 matches or None, got {self.unchecked_below}")
        if self.cross_scale is not None and not 0 < self.cross_scale < 1:
            raise ValueError(f"RDNMatcher cross_scale must be in (0, 1) or None, got {self.cross_scale}")
        if self.cross_scale_below is not None and not 0 <= self.cross_scale_below <= 1:
            below = self.cross_scale_below
            raise ValueError(f"RDNMatcher cross_scale_below must be a share in [0, 1] or None, got {below}")
        if self.full_contrast is not None and not 0 < self.full_contrast <= 1:
            raise ValueError(f"RDNMatcher full_contrast must be in (0, 1] or None, got {self.full_contrast}")

    def settings(self) -> dict[str, Any]:
        """The options that change the matches, JSON-ready (what an export stores to refuse mixing runs)."""
        return {item.name: getattr(self, item.name) for item in dataclasses.fields(self) if item.metadata["stored"]}

    @classmethod
    def option_help(cls) -> dict[str, str]:
        """Each option's one-line help, by name (for a command line)."""
        return {item.name: item.metadata["help"] for item in dataclasses.fields(cls)}
