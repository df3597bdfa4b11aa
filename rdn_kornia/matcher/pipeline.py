"""RDNMatcher: extract, match and refine an image pair on RDN's grid, with kornia ``LocalFeatureMatcher``'s interface.

Grid keypoints let matching use the grid's structure instead of all-pairs distances (O(N) memory, not O(N^2)), in
four stages, each a module of its own under one :class:`~rdn_kornia.matcher.MatcherConfig`:

1. coarse (:class:`~rdn_kornia.matcher.CoarseMatcher`): blocks of grid points matched by their mean descriptors;
2. guided (:class:`~rdn_kornia.matcher.GuidedMatcher`): each block's points matched in the window of image 1 where a
   similarity fitted to its nearest coarse matches lands it, mutually;
3. refined (:class:`~rdn_kornia.matcher.SubpixelRefiner`): the image-1 points moved to the sub-pixel peak of
   descriptor similarity;
4. checked (:class:`~rdn_kornia.matcher.NeighbourCheck`): a refined match kept where the affine fit to its
   neighbours' matches agrees with it.

A pair matched poorly at full size (a strong change of scale, as in forward motion) is also matched across scales:
each image shrunk by :attr:`MatcherConfig.cross_scale <rdn_kornia.matcher.MatcherConfig.cross_scale>` against the
other at full size, the matches of all three joined (:meth:`RDNMatcher.match_pair`).

A match's confidence is ``1 -`` its descriptor distance, scaled down where either image is of low contrast
(:attr:`MatcherConfig.full_contrast <rdn_kornia.matcher.MatcherConfig.full_contrast>`): as the contrast falls, FEN's
descriptors of any two places grow alike, so their distance says ever less. A pair whose estimated peak memory
(:meth:`RDNMatcher.peak_memory`) exceeds what its device has available is refused before anything is allocated.
"""

from __future__ import annotations

import dataclasses
import math
from typing import NamedTuple

import torch
from torch import nn

from ..checks import check_image_layout
from ..cpu import load_adapted_threads
from ..feature import RDNFeature
from ..geometry import coordinate_dtype, grid_shape, scale_points
from ..image import max_side_size, resize_max_side
from ..memory import InsufficientMemoryError, available_memory
from ..models import RDN, RDNMaps
from ..models.fen import LATTICE_STRIDE
from .check import NeighbourCheck
from .coarse import CoarseMatcher
from .config import MatcherConfig
from .grids import grid_stride
from .guided import GUIDANCE, GuidedMatcher
from .subpixel import SubpixelRefiner

__all__ = ["MATCHER_MAX_KEYPOINTS", "MIN_SHRUNK_SIDE", "GridDescription", "RDNMatcher"]

#: the grid cap of :class:`RDNMatcher`'s default feature (where :data:`~rdn_kornia.feature.MAX_KEYPOINTS` bounds
#: brute-force matching's all-pairs distances, which the coarse-to-fine stages do without): a 2000 x 2667 image keeps
#: its stride-4 grid. Widening the grid does not save time here: at stride 8 the refinement reads FEN at every pixel
#: of image 1 (see :meth:`RDNMatcher.peak_memory`). What bounds the cap is the coarse stage's distances between all
#: pairs of blocks, which grow with the square of the points.
MATCHER_MAX_KEYPOINTS = 350_000
#: the shortest side, in pixels, an image shrunk to match across scales may have (:meth:`RDNMatcher.crosses_scales`)
MIN_SHRUNK_SIDE = 32

#: the channels of FEN's map, the largest tensor of a pair: at every pixel, or at the stride-4 lattice points only
_FEN_CHANNELS = 128
#: bytes per grid point of its float32 descriptor, and per pair of blocks of the coarse stage's distances
_DESCRIPTOR_BYTES, _DISTANCE_BYTES = RDN.descriptor_dim * 4, 4
#: the peak is about twice the live tensors: the freed tile activations and temporaries lie beside them
_PEAK_MARGIN = 2


class GridDescription(NamedTuple):
    """One image described on its grid by :meth:`RDNMatcher.describe`.

    Attributes:
        points: the grid :math:`(R, C, 2)`.
        descriptors: its unit descriptors :math:`(R, C, D)`.
        maps: the image's :meth:`~rdn_kornia.RDNDescriptor.encode` maps (for the refinement's pixel windows), or
            ``None`` where they are not kept.
        contrast: the image's contrast (:func:`~rdn_kornia.checks.check_image`), which its matches' confidence
            reads.
    """

    points: torch.Tensor
    descriptors: torch.Tensor
    maps: RDNMaps | None
    contrast: float


class RDNMatcher(nn.Module):
    r"""Extract RDN on both images' grids, match them coarse-to-fine and refine the matches to sub-pixel positions.

    Called like ``kornia.feature.LocalFeatureMatcher``: ``out = matcher({"image0": image0, "image1": image1})``.

    Args:
        feature: the grid feature (default :meth:`RDNFeature.from_pretrained` with ``max_keypoints``
            :data:`MATCHER_MAX_KEYPOINTS`).
        config: the stages' options (default :class:`MatcherConfig`'s defaults).
        options: single options of :class:`MatcherConfig` over ``config``'s, e.g. ``max_residual=None``.

    Shape:
        - Input: ``image0`` :math:`(B, C, H_0, W_0)`, ``image1`` :math:`(B, C, H_1, W_1)` in [0, 1]; optional
          ``mask0`` :math:`(B, 1, H_0, W_0)`, ``mask1`` :math:`(B, 1, H_1, W_1)`.
        - Output: ``keypoints0`` / ``keypoints1`` :math:`(M, 2)`, ``lafs0`` / ``lafs1`` :math:`(1, M, 2, 3)`,
          ``confidence`` :math:`(M,)` (``1 -`` descriptor distance, as kornia's, times the pair's contrast factor:
          see :attr:`MatcherConfig.full_contrast <rdn_kornia.matcher.MatcherConfig.full_contrast>`),
          ``batch_indexes`` :math:`(M,)`.

    Raises:
        InsufficientMemoryError: a pair's :meth:`peak_memory` exceeds the memory available on its device
            (:func:`~rdn_kornia.memory.available_memory`), before anything is allocated; also a ``ValueError``.

    Example:
        >>> matcher = RDNMatcher(RDNFeature(mchan=1).eval(), max_residual=None)
        >>> out = matcher({"image0": torch.rand(1, 3, 64, 64), "image1": torch.rand(1, 3, 64, 64)})
        >>> out["keypoints0"].shape[-1], out["lafs0"].shape[0]
        (2, 1)
    """

    def __init__(self, feature: RDNFeature | None = None, config: MatcherConfig | None = None, **options) -> None:
        super().__init__()
        self.config = dataclasses.replace(config or MatcherConfig(), **options)
        c = self.config
        self.feature = RDNFeature.from_pretrained(max_keypoints=MATCHER_MAX_KEYPOINTS) if feature is None else feature
        self.coarse = CoarseMatcher(c.cell, c.matcher, c.threshold)
        self.guided = GuidedMatcher(c.cell, c.radius, c.neighbours, c.chunk_size)
        self.refiner = SubpixelRefiner(c.refine_radius, c.chunk_size) if c.refine else None
        checked = c.max_residual is not None
        self.check = NeighbourCheck(c.max_residual, c.consistency_radius, c.unchecked_below) if checked else None

    @property
    def settings(self) -> dict:
        """What the matches depend on, JSON-ready: the feature's :attr:`~RDNFeature.settings` and the options."""
        return {"feature": self.feature.settings, "guidance": GUIDANCE, **self.config.settings()}

    @torch.inference_mode()
    @load_adapted_threads()
    def forward(self, data: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """Match each pair ``data["image0"][b]``, ``data["image1"][b]``; the outputs of all pairs, concatenated.

        ``data["mask0"]``, ``data["mask1"]`` :math:`(B, 1, H, W)` (optional) drop the matches whose keypoint lies
        where its image's mask is 0 (the nearest pixel). Unlike ``LocalFeatureMatcher``'s, they act after matching:
        masked grid points still take part in it. Features are always computed here: precomputed ``lafs``,
        ``responses`` or ``descriptors`` are refused; other keys (a data loader's ``K0``, ``depth0``, ...) are ignored.
        Runs with torch's threads lowered where other processes keep the cores busy, as
        :class:`~rdn_kornia.RDNFeature` does (:func:`~rdn_kornia.cpu.load_adapted_threads`).
        """
        if not isinstance(data, dict) or not {"image0", "image1"} <= data.keys():
            keys = sorted(data) if isinstance(data, dict) else type(data).__name__
            raise ValueError(f"RDNMatcher needs a dict with 'image0' and 'image1' (B, C, H, W), got {keys}")
        if precomputed := sorted(key for key in data if key.startswith(("lafs", "responses", "descriptors"))):
            raise ValueError(f"RDNMatcher computes its own features from image0 and image1, got also {precomputed}")
        image0, image1 = data["image0"], data["image1"]
        check_image_layout(image0, "image0")
        check_image_layout(image1, "image1")
        if image0.shape[0] != image1.shape[0]:
            raise ValueError(f"image0 and image1 must hold as many images, got {image0.shape[0]} and {image1.shape[0]}")
        if image0.device != image1.device:
            raise ValueError(f"image0 and image1 must be on one device, got {image0.device} and {image1.device}")
        masks = [_check_mask(data.get(f"mask{i}"), image, f"mask{i}") for i, image in enumerate((image0, image1))]
        pairs = [self.match_pair(image0[b : b + 1], image1[b : b + 1]) for b in range(image0.shape[0])]
        if masks[0] is not None or masks[1] is not None:
            pairs = [_masked(pair, masks[0], masks[1], b) for b, pair in enumerate(pairs)]
        keypoints0, keypoints1, confidence = (torch.cat(parts) for parts in zip(*pairs))
        batch_indexes = torch.cat([torch.full((len(pair[0]),), b, dtype=torch.long) for b, pair in enumerate(pairs)])
        return {
            "keypoints0": keypoints0,
            "keypoints1": keypoints1,
            "lafs0": self.feature.detector.lafs(keypoints0[None], *image0.shape[-2:]),
            "lafs1": self.feature.detector.lafs(keypoints1[None], *image1.shape[-2:]),
            "confidence": confidence,
            "batch_indexes": batch_indexes.to(keypoints0.device),
        }

    @load_adapted_threads()
    def match_pair(self, image0: torch.Tensor, image1: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Keypoints :math:`(M, 2)` in both images and confidences :math:`(M,)` of one pair :math:`(1, C, H, W)`
        (refused with :class:`~rdn_kornia.memory.InsufficientMemoryError` where its :meth:`peak_memory` exceeds the
        memory available).

        Where the pair :meth:`crosses_scales`, the matches of image 1 shrunk by
        :attr:`~MatcherConfig.cross_scale` against image 0 at full size, then of image 0 shrunk against image 1, are
        joined to those at full size, in full-size pixels (a point may then be matched more than once). The
        :attr:`~MatcherConfig.unchecked_below` fallback then counts the matches the check verifies at all three
        together: a pass at a scale that fits the pair adds verified matches, one that fits nothing adds few.
        """
        sizes = (tuple(image0.shape[-2:]), tuple(image1.shape[-2:]))
        self._refuse_unaffordable(sizes, image0.device)
        dense0, dense1 = self._pixel_maps(*sizes)
        grid0, grid1 = self._describe(image0, "image0", dense0), self._describe(image1, "image1", dense1)
        directions = self._directions([(grid0, grid1, None, None)])
        matched = self._kept(directions)
        if self.crosses_scales(len(matched[0]), *sizes):
            shrunk = self._directions(self._shrunk_pairs(image0, image1, grid0, grid1))
            matched = self._kept([full + more for full, more in zip(directions, shrunk)])
        return tuple(part.to(coordinate_dtype(image0.dtype)) for part in matched)

    def crosses_scales(self, num_matches: int, size0: tuple[int, int], size1: tuple[int, int]) -> bool:
        """Whether :meth:`match_pair` matches a pair of ``(H, W)`` sizes across scales after matching it at full size
        kept ``num_matches``: with :attr:`~MatcherConfig.cross_scale` set, fewer matches than
        :attr:`~MatcherConfig.cross_scale_below` times image 0's grid points (both images' with ``both_ways``), and
        both images at least :data:`MIN_SHRUNK_SIDE` px on their shorter side once shrunk."""
        scale, below = self.config.cross_scale, self.config.cross_scale_below
        if scale is None or min(*size0, *size1) * scale < MIN_SHRUNK_SIDE:
            return False
        if below is None:
            return True
        grids = (size0, size1) if self.config.both_ways else (size0,)  # the grids matched from
        return num_matches < below * sum(len(self.feature.detector.keypoints(*size)) for size in grids)

    def _shrunk_pairs(
        self, image0: torch.Tensor, image1: torch.Tensor, grid0: GridDescription, grid1: GridDescription
    ) -> list[tuple[GridDescription, GridDescription, torch.Tensor | None, torch.Tensor | None]]:
        """Image 0 at full size (``grid0``) with image 1 shrunk, and image 0 shrunk with image 1 (``grid1``), each
        with the scales ``(W' / W, H' / H)`` of the shrunk image (``None`` at full size) for :meth:`_directions`."""
        (shrunk0, scale0), (shrunk1, scale1) = (self._shrunk(image) for image in (image0, image1))
        full0, full1 = tuple(image0.shape[-2:]), tuple(image1.shape[-2:])
        small1 = self._describe(shrunk1, "image1", self._pixel_maps(full0, tuple(shrunk1.shape[-2:]))[1])
        small0 = self._describe(shrunk0, "image0", self._pixel_maps(tuple(shrunk0.shape[-2:]), full1)[0])
        return [(grid0, small1, None, scale1), (small0, grid1, scale0, None)]

    def _shrunk(self, image: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``image`` :math:`(1, C, H, W)` shrunk by :attr:`~MatcherConfig.cross_scale` (area interpolation), and the
        scale ``(W' / W, H' / H)`` :math:`(2,)` it took."""
        return resize_max_side(image, self._shrunk_side(tuple(image.shape[-2:])))

    def _shrunk_side(self, size: tuple[int, int]) -> int:
        """The long side of an image of ``(H, W)`` ``size`` shrunk by :attr:`~MatcherConfig.cross_scale`."""
        return round(max(size) * self.config.cross_scale)

    @load_adapted_threads()
    def describe(self, image: torch.Tensor, name: str = "image", dense: bool = False) -> GridDescription:
        """One image :math:`(1, C, H, W)` described on its grid, to match with others by :meth:`match_described`
        (``dense``: FEN at every pixel, faster for the pixel windows of :meth:`needs_pixels`); refused like
        :meth:`match_pair` where its :meth:`peak_memory` exceeds the memory available."""
        self._refuse_unaffordable((tuple(image.shape[-2:]),), image.device, dense)
        return self._describe(image, name, dense)

    def _describe(self, image: torch.Tensor, name: str, dense: bool = False) -> GridDescription:
        points = self.grid(image)
        maps = self.feature.descriptor.encode(image, dense=dense, name=name)
        descriptors = self.feature.descriptor.describe(maps, points.reshape(1, -1, 2)).reshape(*points.shape[:2], -1)
        return GridDescription(points, descriptors, maps, float(maps.contrast[0]))

    def peak_memory(self, size0: tuple[int, int], size1: tuple[int, int] | None = None, dense: bool = False) -> int:
        """About the most memory in bytes, on the images' device, of :meth:`match_pair` of two images of ``(H, W)``
        ``size0`` and ``size1``, or with ``size1`` ``None`` of :meth:`describe` of one of ``size0`` (``dense``).

        It counts what grows with the pixels: FEN's 128-channel map of each image (float32, bfloat16 under the
        descriptor's ``bf16``), at every pixel where the network is not a lattice one or where FEN must run off the
        grid (an image refined into where :meth:`needs_pixels`: image 1, and image 0 with ``both_ways``; the
        described image with ``dense``), else at its stride-4 lattice only; the grid descriptors; and the coarse
        stage's distances between all pairs of blocks; with :attr:`~MatcherConfig.cross_scale`, also the shrunk
        images' maps and descriptors. All of it twice over, for the freed tile activations and
        temporaries beside it. The weights, the images given and one tile's activations do not grow with the images
        and are left out.

        Example:
            >>> matcher = RDNMatcher(RDNFeature(mchan=1).eval())
            >>> matcher.peak_memory((480, 640), (480, 640)) < 2**30
            True
            >>> matcher.peak_memory((3000, 4000), (3000, 4000)) > 30 * matcher.peak_memory((480, 640), (480, 640))
            True
        """
        sizes = (size0,) if size1 is None else (size0, size1)
        dense_maps = (dense,) if size1 is None else self._pixel_maps(size0, size1)
        described = [self._described_bytes(size, dense_map) for size, dense_map in zip(sizes, dense_maps)]
        total = sum(size_bytes for size_bytes, _ in described)
        if size1 is not None:
            total += _DISTANCE_BYTES * described[0][1] * described[1][1]
        if size1 is not None and self.config.cross_scale is not None:  # the shrunk images' beside the full ones
            for size, dense_map in zip(sizes, dense_maps):
                shrunk = max_side_size(*size, self._shrunk_side(size))
                total += self._described_bytes(shrunk, dense_map)[0]
        return _PEAK_MARGIN * total

    def _described_bytes(self, size: tuple[int, int], dense: bool) -> tuple[int, int]:
        """The bytes of FEN's map and the grid descriptors of an image of ``(H, W)`` ``size`` (FEN at every pixel
        with ``dense``, or where the network is not a lattice one), and its coarse blocks."""
        (height, width), detector, descriptor = size, self.feature.detector, self.feature.descriptor
        stride = detector.effective_stride(height, width)
        rows, cols = grid_shape(height, width, stride, detector.offset(stride))
        on_lattice = descriptor.config["lattice"] and not dense  # FEN at the lattice points only
        pixels = height * width / (LATTICE_STRIDE**2 if on_lattice else 1)
        pixel_bytes = _FEN_CHANNELS * (2 if descriptor.bf16 else 4)
        blocks = math.ceil(rows / self.config.cell) * math.ceil(cols / self.config.cell)
        return int(pixel_bytes * pixels) + _DESCRIPTOR_BYTES * rows * cols, blocks

    def _pixel_maps(self, size0: tuple[int, int], size1: tuple[int, int]) -> tuple[bool, bool]:
        """Which images of a pair of ``(H, W)`` sizes :meth:`match_pair` describes at every pixel: those refined into
        whose pixel windows read off the grid (image 1, and image 0 with ``both_ways``)."""
        return self.config.both_ways and self._reads_pixels(size0), self._reads_pixels(size1)

    def _reads_pixels(self, size: tuple[int, int]) -> bool:
        """:meth:`needs_pixels` of the grid of an image refined into of ``(H, W)`` ``size``, from its size alone."""
        stride = self.feature.detector.effective_stride(*size)
        return self.refiner is not None and self.refiner.window_radius(stride) > 0

    def _refuse_unaffordable(
        self, sizes: tuple[tuple[int, int], ...], device: torch.device, dense: bool = False
    ) -> None:
        """Raise :class:`~rdn_kornia.memory.InsufficientMemoryError` where the :meth:`peak_memory` of a pair (or of
        one image, ``dense``) of ``(H, W)`` ``sizes`` exceeds the memory available on ``device``, naming the sizes,
        both amounts and what would fit."""
        needed, available = self.peak_memory(*sizes, dense=dense), available_memory(device)
        if available is None or needed <= available:
            return

        def fits(long_side: int) -> bool:
            shrunk = (max_side_size(*size, long_side) for size in sizes)
            return self.peak_memory(*shrunk, dense=dense) <= available

        fitting = next((2**k for k in range(14, 7, -1) if fits(2**k)), None)
        advice = [
            "free some memory: not even a long side of 256 px fits"
            if fitting is None
            else f"shrink the images to a long side of {fitting} px (rdn_kornia.image.resize_max_side)"
        ]
        if len(sizes) == 2 and any(self._pixel_maps(*sizes)):
            advice.append("refine_radius=0 (no pixel windows: FEN on the grids only)")
        if self.feature.detector.max_keypoints is None:
            advice.append("an RDNFeature max_keypoints (fewer grid points)")
        images = " and ".join(f"{width} x {height} px" for height, width in sizes)
        raise InsufficientMemoryError(
            f"{'matching' if len(sizes) == 2 else 'describing'} {images} needs about {needed / 2**30:.1f} GiB, more "
            f"than the {available / 2**30:.1f} GiB available on {device}: {', or '.join(advice)}"
        )

    def needs_pixels(self, points1: torch.Tensor) -> bool:
        """Whether refining matches into an image-1 grid :math:`(R, C, 2)` reads its image's maps off the grid."""
        return self.refiner is not None and self.refiner.window_radius(float(grid_stride(points1).max())) > 0

    @load_adapted_threads()
    def match_described(
        self, grid0: GridDescription, grid1: GridDescription
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """:meth:`match_pair` of two images from :meth:`describe`: keypoints :math:`(M, 2)` and confidences
        :math:`(M,)` in the grids' float32. ``grid1.maps`` may be ``None`` where :meth:`needs_pixels` is false (and
        ``grid0.maps`` too with ``both_ways``, whose matches are those of ``grid0`` into ``grid1``, then those of
        ``grid1`` into ``grid0`` with their sides swapped)."""
        return self._kept(self._directions([(grid0, grid1, None, None)]))

    def _directions(
        self, pairs: list[tuple[GridDescription, GridDescription, torch.Tensor | None, torch.Tensor | None]]
    ) -> list[list[tuple[torch.Tensor, ...]]]:
        """The matches of pairs of descriptions ``(grid0, grid1, scale0, scale1)``, per direction (one, two with
        ``both_ways``: grid 1 into grid 0, its sides swapped back) and pair: :meth:`_match_one_way`'s keypoints in
        full-size pixels, confidences and which the check verifies."""
        directions = [[self._match_one_way(grid0, grid1, scale0, scale1) for grid0, grid1, scale0, scale1 in pairs]]
        if self.config.both_ways:
            reverse = [self._match_one_way(grid1, grid0, scale1, scale0) for grid0, grid1, scale0, scale1 in pairs]
            directions.append(
                [(points0, points1, confidence, verified) for points1, points0, confidence, verified in reverse]
            )
        return directions

    def _kept(
        self, directions: list[list[tuple[torch.Tensor, ...]]]
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """The joined matches of :meth:`_directions`: in each direction those the neighbours' check verifies, or
        all of them where it verifies fewer than :attr:`~MatcherConfig.unchecked_below` over all its pairs."""
        kept = []
        for matches in directions:
            keep_all = self.check is None or self.check.falls_back(sum(int(verified.sum()) for *_, verified in matches))
            for points0, points1, confidence, verified in matches:
                kept.append(
                    (points0, points1, confidence)
                    if keep_all
                    else (points0[verified], points1[verified], confidence[verified])
                )
        return tuple(torch.cat(part) for part in zip(*kept))

    def _match_one_way(
        self, grid0: GridDescription, grid1: GridDescription, scale0: torch.Tensor | None, scale1: torch.Tensor | None
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """``grid0``'s matches into ``grid1``: keypoints :math:`(M, 2)` in the full-size pixels of descriptions of
        images shrunk by ``scale0`` / ``scale1`` (``None``: at full size), confidences :math:`(M,)`, and which the
        neighbours' check verifies :math:`(M,)` (all without a check, or without refinement)."""
        (points0, descriptors0, _, contrast0), (points1, descriptors1, maps1, contrast1) = grid0, grid1
        if maps1 is None and self.needs_pixels(points1):
            raise ValueError("the refinement's pixel windows read image 1's maps: describe it with its maps kept")
        evidence = self.contrast_factor(min(contrast0, contrast1))
        if evidence == 0:  # a uniform image: nothing to match
            none = descriptors0.new_zeros(0)
            return points0.new_zeros(0, 2), points1.new_zeros(0, 2), none, none.bool()
        index0, index1, similarity = self.match_grids(descriptors0, points0, descriptors1, points1)
        if self.config.max_distance is not None:
            kept = similarity >= 1 - self.config.max_distance**2 / 2  # distance <= max_distance
            index0, index1, similarity = index0[kept], index1[kept], similarity[kept]
        keypoints0, keypoints1 = points0.reshape(-1, 2)[index0], points1.reshape(-1, 2)[index1]
        verified = torch.ones_like(index0, dtype=torch.bool)
        if self.refiner is not None and len(index0):
            flat0, descriptor = descriptors0.flatten(0, 1), self.feature.descriptor
            keypoints1 = self.refiner(descriptor, maps1, flat0, index0, similarity, descriptors1, points1, index1)
            if self.check is not None:
                verified = self.check(points0, index0, points1, keypoints1, fallback=False)
        if scale0 is not None:  # the scales of resize_max_side are on the CPU
            keypoints0 = scale_points(keypoints0, 1 / scale0.to(keypoints0))
        if scale1 is not None:
            keypoints1 = scale_points(keypoints1, 1 / scale1.to(keypoints1))
        return keypoints0, keypoints1, evidence * (1 - (2 - 2 * similarity).clamp(min=0).sqrt()), verified

    def contrast_factor(self, contrast: float) -> float:
        """What the confidences of a pair whose lower image contrast is ``contrast`` are scaled by: ``contrast /``
        :attr:`~MatcherConfig.full_contrast` up to 1 (1 at any contrast where that is ``None``)."""
        full = self.config.full_contrast
        return 1.0 if full is None else min(1.0, contrast / full)

    @load_adapted_threads()
    def match_grids(
        self, descriptors0: torch.Tensor, points0: torch.Tensor, descriptors1: torch.Tensor, points1: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """The coarse and guided stages on two grids of unit descriptors :math:`(R_i, C_i, D)` at pixels
        :math:`(R_i, C_i, 2)`: flat indices :math:`(M,)` into each grid and the cosine similarities :math:`(M,)`."""
        from0, to1 = self.coarse(descriptors0, points0, descriptors1, points1)
        # the windows score in bfloat16 where the descriptors were computed in it (twice as fast with AMX)
        scoring = torch.bfloat16 if self.feature.descriptor.bf16 else descriptors0.dtype
        return self.guided(descriptors0, points0, descriptors1, points1, from0, to1, scoring)

    def num_keypoints(self, image: torch.Tensor) -> int:
        """The grid points of an image :math:`(B, C, H, W)`: the keypoints this matcher matches."""
        return len(self.feature.detector.keypoints(*image.shape[-2:]))

    def grid(self, image: torch.Tensor) -> torch.Tensor:
        """The grid points of an image as :math:`(R, C, 2)` (the detector's border keeps the grid rectangular)."""
        height, width = image.shape[-2:]
        points = self.feature.detector.keypoints(height, width, image.device)
        if len(points) == 0:
            detector = self.feature.detector
            raise ValueError(
                f"no grid keypoint lies on a {height}x{width} image with stride {detector.stride} and border "
                f"{detector.border}: the image is too small for the grid, or the stride too large for the image"
            )
        rows = points[:, 1].unique().numel()
        return points.reshape(rows, -1, 2)


def _check_mask(mask: torch.Tensor | None, image: torch.Tensor, name: str) -> torch.Tensor | None:
    """``mask`` :math:`(B, 1, H, W)` of ``image`` :math:`(B, C, H, W)`, checked (``None`` passes)."""
    if mask is None:
        return None
    if not isinstance(mask, torch.Tensor):
        raise TypeError(f"{name} must be a torch.Tensor, got {type(mask).__name__}")
    expected = (image.shape[0], 1, *image.shape[-2:])
    if tuple(mask.shape) != expected:
        raise ValueError(f"{name} must have shape {expected} like its image, got {tuple(mask.shape)}")
    if mask.device != image.device:
        raise ValueError(f"{name} must be on its image's device {image.device}, got {mask.device}")
    return mask


def _masked(pair: tuple, mask0: torch.Tensor | None, mask1: torch.Tensor | None, b: int) -> tuple:
    """One pair's ``(keypoints0, keypoints1, confidence)`` without the matches on a 0 of ``mask0[b]`` or
    ``mask1[b]``."""
    keypoints0, keypoints1, confidence = pair
    keep = torch.ones_like(confidence, dtype=torch.bool)
    for mask, keypoints in ((mask0, keypoints0), (mask1, keypoints1)):
        if mask is not None:
            height, width = mask.shape[-2:]
            x, y = keypoints.round().long().unbind(-1)
            keep &= mask[b, 0, y.clamp(0, height - 1), x.clamp(0, width - 1)] > 0
    return keypoints0[keep], keypoints1[keep], confidence[keep]
