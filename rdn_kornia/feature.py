"""RDN as kornia local features: a uniform grid detector, the RDN descriptor, and both as a ``LocalFeature``."""

from __future__ import annotations

import hashlib
from contextlib import nullcontext
from pathlib import Path

import torch
from kornia.core.check import KORNIA_CHECK_LAF
from kornia.feature import LocalFeature, get_laf_center, laf_from_center_scale_ori, scale_laf
from torch import nn

from .checks import check_image_layout
from .cpu import int8_supported, load_adapted_threads, native_bf16, require_bf16_kernels
from .geometry import coordinate_dtype, grid_points, grid_shape
from .models import RDN, RDNMaps, optimize_for_inference
from .models.fen import LATTICE_STRIDE
from .weights import DEFAULT_WEIGHTS, int8_calibration, load_rdn

__all__ = [
    "GRID_STRIDE",
    "MAX_KEYPOINTS",
    "DenseGridDetector",
    "RDNDescriptor",
    "RDNFeature",
    "build_rdn_feature",
    "native_bf16",
    "resolve_bf16",
]

#: :class:`RDNFeature`'s grid spacing: the largest stride whose worst quantisation error, ``stride / sqrt(2)`` = 2.8 px,
#: stays within the 3-px correctness threshold (README, "Why stride 4").
GRID_STRIDE = 4
#: :class:`RDNFeature`'s cap on keypoints per image (above it the grid widens evenly, or a matchability head keeps the
#: best-scored points): mutual-NN matching of two images then needs at most ``20000**2`` float32 distances. A 480 x 640
#: image keeps its full stride-4 grid.
MAX_KEYPOINTS = 20_000


def resolve_bf16(bf16: bool | None) -> bool:
    """``bf16`` as asked, or for ``None`` whether this machine's CPU has native bf16 (:func:`native_bf16`)."""
    return native_bf16() if bf16 is None else bool(bf16)


class DenseGridDetector(nn.Module):
    r"""Keypoints on a uniform grid instead of detected ones: pixel ``stride * i + stride // 2`` in x and y.

    A grid on FEN's stride-4 lattice (pixels ``4 j + 2``: strides 4, 12, 20, ..., the default 4 included), where a
    lattice model has FEN without running it anywhere else, stays on it when ``max_keypoints`` widens it: the
    spacing grows in steps of 4 and the grid starts at the lattice pixel at or just below ``stride / 2`` (2 for
    stride 8, 6 for 16). Other grids widen in 1-pixel steps.

    The LAF scale is ``stride`` and the orientation 0. All images of a batch get the same grid; where ``mask`` is 0
    the slot is filled with a zero LAF and response 0 (kornia's padding, dropped by ``LocalFeatureMatcher``).

    Args:
        stride: grid spacing in pixels.
        border: drop grid points closer than this many pixels to the image edge.
        max_keypoints: widen the spacing until the grid has at most this many points (see above).

    Shape:
        - Input: :math:`(B, C, H, W)` (only the size is read), mask :math:`(B, 1, H, W)`.
        - Output: LAFs :math:`(B, N, 2, 3)` and responses :math:`(B, N)`.

    Example:
        >>> lafs, responses = DenseGridDetector(stride=8)(torch.rand(2, 3, 32, 64))
        >>> lafs.shape, responses.shape
        (torch.Size([2, 32, 2, 3]), torch.Size([2, 32]))
    """

    def __init__(self, stride: int = 8, border: int = 0, max_keypoints: int | None = None) -> None:
        super().__init__()
        if stride < 1:
            raise ValueError(f"stride must be >= 1, got {stride}")
        if border < 0:
            raise ValueError(f"border must be >= 0, got {border}")
        if max_keypoints is not None and max_keypoints < 1:
            raise ValueError(f"max_keypoints must be >= 1 or None, got {max_keypoints}")
        self.stride = stride
        self.border = border
        self.max_keypoints = max_keypoints

    def effective_stride(self, height: int, width: int) -> int:
        """The spacing used for an image of ``height`` x ``width`` once ``max_keypoints`` is applied."""
        stride = self.stride
        step = LATTICE_STRIDE if self.on_lattice else 1
        if self.max_keypoints is not None:
            while stride < max(height, width) and _count(grid_shape(height, width, stride, self.offset(stride))) > (
                self.max_keypoints
            ):
                stride += step
        return stride

    @property
    def on_lattice(self) -> bool:
        """Whether the grid lies on FEN's stride-4 lattice (see the class)."""
        return self.stride % (2 * LATTICE_STRIDE) == LATTICE_STRIDE

    def offset(self, stride: int) -> int:
        """Where the grid of spacing ``stride`` starts in x and y (see the class)."""
        if not self.on_lattice:
            return stride // 2
        half = LATTICE_STRIDE // 2
        return (stride // 2 - half) // LATTICE_STRIDE * LATTICE_STRIDE + half

    def keypoints(
        self, height: int, width: int, device: torch.device | None = None, widen: bool = True
    ) -> torch.Tensor:
        """The grid ``(x, y)`` of an image of ``height`` x ``width``, :math:`(N, 2)`; without ``widen`` at
        ``stride`` whatever ``max_keypoints`` says."""
        stride = self.effective_stride(height, width) if widen else self.stride
        points = grid_points(height, width, stride, device=device, offset=self.offset(stride))
        if self.border > 0:
            inside = (points >= self.border).all(-1)
            inside &= (points[:, 0] <= width - 1 - self.border) & (points[:, 1] <= height - 1 - self.border)
            points = points[inside]
        return points

    def lafs(self, centres: torch.Tensor, height: int, width: int, widen: bool = True) -> torch.Tensor:
        """LAFs :math:`(B, N, 2, 3)` at points :math:`(B, N, 2)` of an image of ``height`` x ``width``: the grid's
        stride as scale (without ``widen``, ``stride`` itself), orientation 0."""
        stride = self.effective_stride(height, width) if widen else self.stride
        scale = centres.new_full((*centres.shape[:2], 1, 1), float(stride))
        return laf_from_center_scale_ori(centres, scale, centres.new_zeros(*centres.shape[:2], 1))

    @staticmethod
    def keep(points: torch.Tensor, mask: torch.Tensor | None, image: torch.Tensor) -> torch.Tensor | None:
        """Where ``mask`` :math:`(B, 1, H, W)` of ``image`` :math:`(B, C, H, W)` is non-zero at ``points``
        :math:`(N, 2)`, :math:`(B, N)` bool (``None`` without a mask)."""
        if mask is None:
            return None
        batch, _, height, width = image.shape
        if mask.shape[0] != batch or mask.shape[-2:] != (height, width) or mask.numel() != batch * height * width:
            raise ValueError(f"mask must have shape ({batch}, 1, {height}, {width}), got {tuple(mask.shape)}")
        index = points[:, 1].long() * width + points[:, 0].long()
        return mask.reshape(batch, -1)[:, index] > 0

    def forward(self, image: torch.Tensor, mask: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        if not isinstance(image, torch.Tensor):
            raise TypeError(f"image must be a torch.Tensor, got {type(image).__name__}")
        if image.ndim != 4:
            raise ValueError(f"image must have shape (B, C, H, W), got {tuple(image.shape)}")
        batch, _, height, width = image.shape
        points = self.keypoints(height, width, image.device).to(coordinate_dtype(image.dtype))
        lafs = self.lafs(points.unsqueeze(0).expand(batch, -1, -1), height, width)
        responses = points.new_ones(batch, len(points))
        if mask is not None:
            keep = self.keep(points, mask, image)
            lafs = lafs * keep[..., None, None]
            responses = responses * keep
        return lafs, responses


def _count(shape: tuple[int, int]) -> int:
    return shape[0] * shape[1]


class RDNDescriptor(nn.Module):
    r"""RDN descriptors at LAF centres (kornia's descriptor contract: ``descriptor(image, lafs)``).

    Descriptors are computed in two stages that callers may also use directly: :meth:`encode` (FEN's map and HFFM's
    pooled maps, once per image) and :meth:`describe` (the pointwise head at any points), never the full
    :math:`H \times W \times 256` map. :meth:`dense` gives that map for training and visualisation.

    Args:
        weights: ``None`` for an untrained network of ``mchan`` / ``pool_sizes``; a name of
            :data:`~rdn_kornia.weights.PRETRAINED` (``"realphoto_wide_m2"``, the shipped default; ``"realphoto"``;
            ``"realphoto_m1"``; ``"builtin"``) or the path of a checkpoint of this library (exported or a
            Lightning ``.ckpt``), whose own ``mchan`` and ``pool_sizes`` are used.
        mchan: FEN width multiplier (4 = R2D2 and the paper); with ``weights`` it must match the file or be ``None``.
        pool_sizes: HFFM's pooling cell sizes in pixels; with ``weights`` likewise.
        lattice: HFFM pools FEN's stride-4 grid samples only, so that FEN runs on that grid alone (see
            :class:`~rdn_kornia.models.RDN`); with ``weights`` likewise.
        bf16: compute under bfloat16 autocast (descriptors returned in the input's dtype): faster on CPUs with
            AMX / AVX512-BF16; descriptors differ slightly. On a CPU without oneDNN's bfloat16 convolutions (e.g.
            AVX2 only) the first call refuses ``True`` with :class:`~rdn_kornia.cpu.Bf16Unsupported`.
            ``None``: on where this machine's CPU has native bf16 (:func:`native_bf16`, the default of
            :meth:`RDNFeature.from_pretrained`); :attr:`bf16` holds the choice made.
        optimize: inference only: fold BatchNorm into the convolutions, run each convolution as one oneDNN primitive
            (its ReLU fused; the same bits for any number of threads) and use channels-last memory
            (:func:`~rdn_kornia.models.optimize_for_inference`): the same descriptors, faster.
        compile: with ``optimize``, also compile FEN with inductor (seconds per new image size).
        int8: with ``optimize``, run FEN in int8 on oneDNN (:meth:`~rdn_kornia.models.FEN.quantize`), with the
            activation ranges shipped for these weights (:func:`~rdn_kornia.weights.int8_calibration`), on images on
            the CPU (float32 on other devices); descriptors differ from float32 ones by rounding. Not with ``bf16`` or
            ``compile``; refused with :class:`~rdn_kornia.cpu.Int8Unsupported` where oneDNN has no int8
            convolutions (e.g. ARM). ``None`` (the default of :meth:`RDNFeature.from_pretrained`): on where ``bf16``
            is ``None`` and resolves to off (no native bf16), oneDNN has int8 convolutions, ``optimize`` is on without
            ``compile`` and a calibration ships for the weights; :attr:`int8` tells whether FEN is quantized. Training
            runs float32 either way.

    Shape:
        - Input: image :math:`(B, 3, H, W)` RGB or :math:`(B, 1, H, W)` grey in [0, 1], LAFs :math:`(B, N, 2, 3)`.
        - Output: :math:`(B, N, 256)`, unit length, in the image's dtype (float64 is computed in float32).

    Example:
        >>> lafs, _ = DenseGridDetector(stride=16)(torch.rand(1, 3, 32, 32))
        >>> RDNDescriptor(mchan=1).eval()(torch.rand(1, 3, 32, 32), lafs).shape
        torch.Size([1, 4, 256])
    """

    def __init__(
        self,
        weights: str | Path | None = None,
        mchan: int | None = None,
        pool_sizes: tuple[int, ...] | None = None,
        lattice: bool | None = None,
        bf16: bool | None = False,
        optimize: bool = False,
        compile: bool = False,
        int8: bool | None = False,
    ) -> None:
        super().__init__()
        if compile and not optimize:
            raise ValueError("compile=True needs optimize=True (it compiles the optimised network)")
        if int8 and (not optimize or compile or bf16):
            raise ValueError(
                f"int8=True runs the optimised float network's FEN in int8: it needs optimize=True, compile=False and "
                f"bf16 False or None, got optimize={optimize}, compile={compile}, bf16={bf16}"
            )
        if weights is None:
            rdn = RDN(
                mchan=4 if mchan is None else mchan,
                pool_sizes=(64, 32, 16, 8) if pool_sizes is None else pool_sizes,
                lattice=bool(lattice),
            )
        else:
            rdn = load_rdn(weights)
            _refuse_mismatch(weights, "mchan", mchan, rdn.config["mchan"])
            _refuse_mismatch(
                weights, "pool_sizes", None if pool_sizes is None else list(pool_sizes), rdn.config["pool_sizes"]
            )
            _refuse_mismatch(weights, "lattice", lattice, rdn.config["lattice"])
        self.config = rdn.config
        self.weights_sha256 = _digest(rdn)
        ranges = int8_calibration(self.weights_sha256) if int8 is not False else None
        if int8 is None:  # int8 where nothing else was asked and bf16 is not native
            int8 = bf16 is None and not native_bf16() and optimize and not compile and int8_supported()
            int8 = int8 and ranges is not None
        self.bf16 = False if int8 else resolve_bf16(bf16)
        self.rdn = optimize_for_inference(rdn, compile=compile) if optimize else rdn
        if int8:
            self.rdn.fen.quantize(self._int8_ranges(weights, ranges))

    @property
    def int8(self) -> bool:
        """Whether FEN runs in int8 (:meth:`~rdn_kornia.models.FEN.quantize`), as chosen here or quantized since."""
        return self.rdn.fen.int8_ranges is not None

    def _int8_ranges(
        self, weights: str | Path | None, ranges: tuple[tuple[float, float], ...] | None
    ) -> tuple[tuple[float, float], ...]:
        """The shipped ``ranges`` of these weights, refused with the way to calibrate where none ship."""
        if ranges is None:
            which = "an untrained network" if weights is None else f"the weights {weights}"
            raise ValueError(
                f"no int8 calibration ships for {which} (sha256 {self.weights_sha256[:12]}...): "
                "measure their ranges with rdn_kornia.models.int8.calibrate_int8(rdn.fen, images) and pass them to "
                "rdn.fen.quantize(ranges) of the optimised network"
            )
        return ranges

    def _autocast(self, device: torch.device):
        if not self.bf16:
            return nullcontext()
        if device.type == "cpu":
            require_bf16_kernels()
        return torch.autocast(device.type, dtype=torch.bfloat16)

    @load_adapted_threads()
    def encode(self, image: torch.Tensor, dense: bool = False, name: str = "image") -> RDNMaps:
        """FEN's map and HFFM's pooled maps of an image batch :math:`(B, C, H, W)` (checked, and named ``name`` in
        errors), for :meth:`describe` (``dense``: FEN at every pixel even where only the grid is needed, for many
        points off the grid)."""
        check_image_layout(image, name)  # before float() could hide an integer image; the network reads the pixels
        with self._autocast(image.device):
            return self.rdn.encode(image.float(), dense, name)

    @load_adapted_threads()
    def describe(self, maps: RDNMaps, points: torch.Tensor, name: str = "points") -> torch.Tensor:
        """Descriptors :math:`(B, N, 256)` at sub-pixel points :math:`(B, N, 2)` (checked, and named ``name`` in
        errors) from :meth:`encode`'s maps, in the points' float dtype."""
        if not isinstance(points, torch.Tensor) or not points.is_floating_point():
            got = points.dtype if isinstance(points, torch.Tensor) else type(points).__name__
            raise TypeError(f"{name} must be a float tensor (B, N, 2), got {got}")
        with self._autocast(points.device):
            return self.rdn.describe(maps, points.float(), name=name).to(points.dtype)

    @property
    def has_matchability(self) -> bool:
        """Whether the weights carry a matchability head (:meth:`matchability`)."""
        return self.rdn.matchability is not None

    @load_adapted_threads()
    def matchability(self, maps: RDNMaps, points: torch.Tensor, name: str = "points") -> torch.Tensor:
        """The matchability head's probabilities :math:`(B, N)` in [0, 1] at ``points`` :math:`(B, N, 2)` (their
        nearest pixels) from :meth:`encode`'s maps: how likely each point's descriptor finds its true match
        (:meth:`RDN.matchability_at <rdn_kornia.models.RDN.matchability_at>`), in the points' float dtype.

        Raises:
            ValueError: the weights have no matchability head (:attr:`has_matchability`).
        """
        with self._autocast(points.device):
            return self.rdn.matchability_at(maps, points.float(), name).to(points.dtype)

    @load_adapted_threads()
    def forward(self, image: torch.Tensor, lafs: torch.Tensor) -> torch.Tensor:
        check_image_layout(image)
        KORNIA_CHECK_LAF(lafs)
        if lafs.shape[0] != image.shape[0]:
            raise ValueError(f"lafs batch size {lafs.shape[0]} differs from the image batch size {image.shape[0]}")
        points = get_laf_center(lafs).to(coordinate_dtype(image.dtype))
        maps = self.encode(image)
        if points.shape[1] == 0:
            return image.new_zeros(image.shape[0], 0, RDN.descriptor_dim)
        return self.describe(maps, points, "LAF centres").to(image.dtype)

    @load_adapted_threads()
    def dense(self, image: torch.Tensor) -> torch.Tensor:
        """Dense descriptors :math:`(B, 256, H, W)` of an image :math:`(B, C, H, W)`, in the image's dtype."""
        check_image_layout(image)
        with self._autocast(image.device):
            return self.rdn(image.float()).to(image.dtype)


def _refuse_mismatch(weights: str | Path, name: str, asked: object, stored: object) -> None:
    if asked is not None and asked != stored:
        raise ValueError(f"{name}={asked} was asked for, but the weights {weights} hold {name}={stored}: drop {name}")


def _digest(rdn: RDN) -> str:
    """SHA-256 of the network's float32 state dict before any folding: the same on every torch build."""
    digest = hashlib.sha256()
    for key, value in sorted(rdn.state_dict().items()):
        digest.update(key.encode())
        digest.update(value.detach().cpu().float().contiguous().numpy().tobytes())
    return digest.hexdigest()


class RDNFeature(LocalFeature):
    r"""RDN on a uniform grid as one kornia ``LocalFeature``: ``lafs, responses, descriptors = feature(image)``.

    With weights that carry a matchability head (:attr:`RDNDescriptor.has_matchability`) the responses are its
    probabilities, and where the grid at ``stride`` has more than ``max_keypoints`` points the best-scored ones are
    kept, best first, instead of a wider grid. Without one, the responses are 1 and the grid widens.

    Each call runs with torch's threads lowered where other processes keep the machine's cores busy, and set back
    after (:func:`~rdn_kornia.cpu.load_adapted_threads`; ``RDN_KORNIA_ADAPTIVE_THREADS=0`` keeps them), as the
    public calls of :class:`RDNDescriptor` (``forward``, ``encode``, ``describe``, ``matchability``, ``dense``) and
    :class:`~rdn_kornia.matcher.RDNMatcher` (``forward``, ``match_pair``, ``describe``, ``match_described``,
    ``match_grids``) do.

    Args:
        weights: ``None`` (untrained), a shipped name (``"realphoto_wide_m2"``) or a checkpoint path (see
            :class:`RDNDescriptor`); :meth:`from_pretrained` is the usual way to load weights.
        stride: grid spacing in pixels (default :data:`GRID_STRIDE`).
        border: grid points closer than this to the edge are dropped.
        max_keypoints: an upper bound on the keypoints per image (default :data:`MAX_KEYPOINTS`): above it the
            best-scored grid points are kept, or the grid is widened evenly without a matchability head; ``None``
            keeps every grid point.
        mchan: FEN width multiplier of an untrained network.
        pool_sizes: HFFM's pooling cell sizes of an untrained network.
        lattice, bf16, optimize, compile, int8: see :class:`RDNDescriptor`.

    Example:
        >>> import kornia.feature as KF
        >>> matcher = KF.LocalFeatureMatcher(RDNFeature(mchan=1), KF.DescriptorMatcher("mnn"))
        >>> out = matcher({"image0": torch.rand(1, 3, 64, 64), "image1": torch.rand(1, 3, 64, 64)})
        >>> out["keypoints0"].shape[-1]
        2
    """

    def __init__(
        self,
        weights: str | Path | None = None,
        stride: int = GRID_STRIDE,
        border: int = 0,
        max_keypoints: int | None = MAX_KEYPOINTS,
        mchan: int | None = None,
        pool_sizes: tuple[int, ...] | None = None,
        lattice: bool | None = None,
        bf16: bool | None = False,
        optimize: bool = False,
        compile: bool = False,
        int8: bool | None = False,
    ) -> None:
        descriptor = RDNDescriptor(
            weights, mchan, pool_sizes, lattice, bf16=bf16, optimize=optimize, compile=compile, int8=int8
        )
        super().__init__(DenseGridDetector(stride, border, max_keypoints), descriptor)

    @load_adapted_threads()
    def forward(
        self, img: torch.Tensor, mask: torch.Tensor | None = None
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """LAFs :math:`(B, N, 2, 3)`, responses :math:`(B, N)` and descriptors :math:`(B, N, 256)` of an image
        :math:`(B, C, H, W)`; where ``mask`` :math:`(B, 1, H, W)` is 0 a slot holds a zero LAF and response 0."""
        if not self.descriptor.has_matchability:
            return super().forward(img, mask)
        check_image_layout(img)
        batch, _, height, width = img.shape
        points = self.detector.keypoints(height, width, img.device, widen=False).to(coordinate_dtype(img.dtype))
        if len(points) == 0:  # the detector's empty grid
            return super().forward(img, mask)
        keep = self.detector.keep(points, mask, img)
        points = points.unsqueeze(0).expand(batch, -1, -1)
        maps = self.descriptor.encode(img)
        responses = self.descriptor.matchability(maps, points, "grid points")
        if keep is not None:
            responses = responses * keep
        limit = self.detector.max_keypoints
        if limit is not None and points.shape[1] > limit:
            responses, best = responses.topk(limit, dim=1)
            points = torch.gather(points, 1, best.unsqueeze(-1).expand(-1, -1, 2))
            keep = None if keep is None else torch.gather(keep, 1, best)
        descriptors = self.descriptor.describe(maps, points, "grid points").to(img.dtype)
        lafs = scale_laf(self.detector.lafs(points, height, width, widen=False), self.scaling_coef)
        if keep is not None:
            lafs = lafs * keep[..., None, None]
        return lafs, responses, descriptors

    def spacing(self, height: int, width: int) -> int:
        """The stride of the grid the keypoints of an image of ``height`` x ``width`` come from: ``stride`` where
        a matchability head picks them (:attr:`RDNDescriptor.has_matchability`), else the widened one."""
        if self.descriptor.has_matchability:
            return self.detector.stride
        return self.detector.effective_stride(height, width)

    @classmethod
    def from_pretrained(
        cls,
        weights: str | Path = DEFAULT_WEIGHTS,
        optimize: bool = True,
        bf16: bool | None = None,
        compile: bool = False,
        int8: bool | None = None,
        **detector_kwargs,
    ) -> RDNFeature:
        """RDN with the shipped weights (default), or those of a local checkpoint file, in eval mode.

        Nothing is downloaded: the shipped weights are inside the package. Nothing outside the module changes once a
        call returns (during one, torch's threads may be lowered: see the class; the ``rdn-kornia`` command also
        keeps freed memory for reuse: :func:`rdn_kornia.memory.keep_freed_memory`).

        Args:
            weights: a shipped name (``"realphoto_wide_m2"``) or the path of a checkpoint written by this library.
            optimize: fold BatchNorm, fuse the ReLUs, use channels-last memory (inference only; same descriptors).
            bf16: bfloat16 autocast; by default where the CPU has native bf16 (:func:`native_bf16`), where it is
                faster; ``True`` is refused at the first call on a CPU without bfloat16 convolutions; ``False`` gives
                float32 descriptors on every machine (see :class:`RDNDescriptor`).
            compile: with ``optimize``, also compile FEN.
            int8: FEN in int8 (see :class:`RDNDescriptor`); by default where ``bf16`` is left unset and
                the CPU has no native bf16, on x86; ``False`` keeps float32 there.
            detector_kwargs: ``stride``, ``border``, ``max_keypoints`` of the grid.
        """
        return cls(weights, optimize=optimize, bf16=bf16, compile=compile, int8=int8, **detector_kwargs).eval()

    @property
    def settings(self) -> dict:
        """What the features depend on, JSON-ready and the same on every torch build: weights digest, network,
        grid, bf16 and int8 (hloc export stores it so that a resumed run never mixes features)."""
        return {
            "weights_sha256": self.descriptor.weights_sha256,
            "rdn": self.descriptor.config,
            "stride": self.detector.stride,
            "border": self.detector.border,
            "max_keypoints": self.detector.max_keypoints,
            "bf16": self.descriptor.bf16,
            "int8": self.descriptor.int8,
        }


def build_rdn_feature(
    weights: str | Path = DEFAULT_WEIGHTS,
    random_init: int | None = None,
    bf16: bool | None = None,
    int8: bool | None = None,
    **detector_kwargs,
) -> RDNFeature:
    """:meth:`RDNFeature.from_pretrained` of ``weights``, or with ``random_init=mchan`` an untrained network of that
    width, seeded so that every run and process builds the same one, in eval mode (an untrained one never in int8:
    it has no calibration).

    Example:
        >>> torch.equal(*(build_rdn_feature(random_init=1).descriptor.rdn.fen.ops[0].weight for _ in range(2)))
        True
    """
    if random_init is None:
        return RDNFeature.from_pretrained(weights, bf16=bf16, int8=int8, **detector_kwargs)
    if int8:
        raise ValueError("int8=True needs the int8 calibration of trained weights; an untrained network has none")
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(0)
        return RDNFeature(mchan=random_init, bf16=bf16, **detector_kwargs).eval()
