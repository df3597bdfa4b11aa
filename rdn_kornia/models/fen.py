"""FEN, the feature extraction network: R2D2's ``Quad_L2Net`` at full resolution (low-level 128-D descriptors)."""

from __future__ import annotations

from collections.abc import Callable, Iterator, Sequence
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import nn

__all__ = [
    "FEN",
    "LATTICE_STRIDE",
    "TILE_SIZE",
    "ConvReLU",
    "OneDNNConv",
    "lattice_samples",
    "load_r2d2_weights",
    "widen_fen",
]

# ImageNet statistics, as R2D2 normalises its input.
_RGB_MEAN = (0.485, 0.456, 0.406)
_RGB_STD = (0.229, 0.224, 0.225)
_R2D2_HEADS = ("clf.", "sal.")

#: the grid on which :meth:`FEN.lattice` evaluates FEN: pixels ``4 i + 2``, :func:`rdn_kornia.geometry.grid_points`
#: with stride 4
LATTICE_STRIDE = 4
# Each conv of FEN evaluated only where the stride-4 grid (pixels 4i + 2) depends on it, as R2D2's strided L2-Net:
# (stride, padding, dilation, crop) on the lattice of its input. Convs 1-2 run at every pixel, conv 3 keeps the even
# pixels (stride-2 lattice, phase 0), conv 4 reads them with dilation 2 / 2, conv 5 keeps every 4th pixel (phase 0),
# conv 6 reads those with dilation 4 / 4. Conv 7 (2x2, dilation 4, reads x - 2 and x + 2) moves to phase 2: with
# padding 1 its output j is pixel 4 (j - 1) + 2, so its first row and column are cropped (and any beyond the image,
# which the dense net never computes and pads with zeros). Convs 8-9 read x -+ 4 and x -+ 8: dilations 2 and 4 on the
# grid. Every zero padding falls on pixels outside the image, as in the dense net, so the grid values are equal.
_LATTICE_CONVS = (
    (1, 1, 1, False),
    (1, 1, 1, False),
    (2, 1, 1, False),
    (1, 1, 1, False),
    (2, 1, 1, False),
    (1, 1, 1, False),
    (1, 1, 1, True),
    (1, 1, 2, False),
    (1, 2, 4, False),
)


#: FEN's default tile side in eval mode: a tile's float32 lattice output with its overlap, (1, 128, 254, 254) for
#: one image, stays within :data:`~rdn_kornia.memory.MMAP_THRESHOLD_MAX` (32 MiB), above which glibc maps every
#: allocation afresh on every call; a 1024-px tile's does not
TILE_SIZE = 960


class FEN(nn.Module):
    r"""Full-resolution L2-Net: every "stride 2" of L2-Net becomes a doubling of the dilation that follows.

    The layers sit at R2D2's ``ops`` indices (conv, BN without affine, ReLU; the last 8x8 conv replaced by three
    2x2 dilated convs), so an R2D2 checkpoint loads with :func:`load_r2d2_weights`. The output is L2-normalised per
    pixel, as R2D2's descriptor. Receptive field: 51 px.

    :meth:`lattice` evaluates the same net only on the stride-4 grid (the à trous equivalence: R2D2's strided
    L2-Net with these weights), equal there to :meth:`forward`; :meth:`region` evaluates a window of pixels.

    :meth:`quantize` runs both nets in int8 at inference (:mod:`rdn_kornia.models.int8`).

    In eval mode an image larger than ``tile_size`` is processed in tiles that overlap by half the receptive field
    (25 px, 28 px for the lattice), which bounds the activation memory by the tile and gives the same output as the
    whole image at once.

    Args:
        mchan: width multiplier; 4 is R2D2's and the paper's.
        dim: output descriptor size.
        tile_size: the side of the tiles (without overlap) in eval mode (default :data:`TILE_SIZE`); ``None``
            never tiles.

    Shape:
        - Input: :math:`(B, 3, H, W)` RGB or :math:`(B, 1, H, W)` grey, float in [0, 1].
        - Output: :math:`(B, dim, H, W)`.

    Example:
        >>> FEN(mchan=1)(torch.rand(1, 3, 33, 20)).shape
        torch.Size([1, 128, 33, 20])
        >>> FEN(mchan=1).lattice(torch.rand(1, 3, 33, 20)).shape  # pixels (4 j + 2, 4 i + 2)
        torch.Size([1, 128, 8, 5])
    """

    receptive_field: int = 51

    def __init__(self, mchan: int = 4, dim: int = 128, tile_size: int | None = TILE_SIZE) -> None:
        super().__init__()
        if mchan < 1:
            raise ValueError(f"mchan must be >= 1, got {mchan}")
        if tile_size is not None and tile_size < 1:
            raise ValueError(f"tile_size must be >= 1 or None, got {tile_size}")
        self.mchan = mchan
        self.dim = dim
        self.tile_size = tile_size
        # (out channels, kernel, dilation, batch norm, relu), in R2D2's order
        layout = [
            (8 * mchan, 3, 1, True, True),
            (8 * mchan, 3, 1, True, True),
            (16 * mchan, 3, 1, True, True),
            (16 * mchan, 3, 2, True, True),
            (32 * mchan, 3, 2, True, True),
            (32 * mchan, 3, 4, True, True),
            (32 * mchan, 2, 4, True, False),
            (32 * mchan, 2, 8, True, False),
            (dim, 2, 16, False, False),
        ]
        ops: list[nn.Module] = []
        in_channels = 3
        for out_channels, kernel, dilation, batch_norm, relu in layout:
            # (k - 1) * d is even for every layer, so symmetric padding keeps H x W for odd and even sizes alike
            ops.append(
                nn.Conv2d(in_channels, out_channels, kernel, padding=(kernel - 1) * dilation // 2, dilation=dilation)
            )
            if batch_norm:
                ops.append(nn.BatchNorm2d(out_channels, affine=False))
            if relu:
                ops.append(nn.ReLU(inplace=True))
            in_channels = out_channels
        self.ops = nn.Sequential(*ops)
        self.register_buffer("rgb_mean", torch.tensor(_RGB_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("rgb_std", torch.tensor(_RGB_STD).view(1, 3, 1, 1), persistent=False)
        self._compiled: dict[int, Callable] = {}  # step -> compiled net (compile)
        self.int8_ranges: tuple[tuple[float, float], ...] | None = None  # quantize
        self._int8_layers: dict[int, list] = {}  # step -> the packed int8 convolutions of int8_ranges

    def forward(self, image: torch.Tensor) -> torch.Tensor:
        return self._evaluate(image, 1)

    def lattice(self, image: torch.Tensor) -> torch.Tensor:
        r"""FEN at the stride-4 grid only, :math:`(B, dim, H_g, W_g)` with ``(H_g, W_g) = grid_shape(H, W, 4)``.

        Entry ``[..., i, j]`` is pixel ``(x, y) = (4 j + 2, 4 i + 2)``, so the map flattened row-major follows
        :func:`rdn_kornia.geometry.grid_points` ``(H, W, 4)``. Equal to ``self(image)[..., 2::4, 2::4]`` in eval mode
        (in training mode BatchNorm's batch statistics come from fewer pixels).
        """
        return self._evaluate(image, LATTICE_STRIDE)

    def region(self, image: torch.Tensor, top: int, bottom: int, left: int, right: int) -> torch.Tensor:
        """``self(image)[..., top:bottom, left:right]`` from that window and its margin only (eval mode: equal)."""
        return self._evaluate(image, 1, (top, bottom, left, right))

    def compile(self, *args, **kwargs) -> None:
        """``torch.compile`` (same arguments) the networks that every entry point runs, tile by tile: the
        full-resolution one (``forward``, :meth:`region`) and the lattice one (:meth:`lattice`).
        ``nn.Module.compile`` would wrap ``forward`` only, which a lattice model's inference never calls."""
        if self.int8_ranges is not None:
            raise ValueError(
                "FEN is int8 (quantize): int8 and compile are either-or; quantize(None) goes back to float"
            )
        self._compiled = {
            1: torch.compile(self._describe, *args, **kwargs),
            LATTICE_STRIDE: torch.compile(self._describe_lattice, *args, **kwargs),
        }

    def quantize(self, ranges: Sequence[Sequence[float]] | None) -> None:
        """Run FEN in int8 at inference (eval mode, without gradients, images on the CPU; float32 otherwise): every
        convolution after the first on oneDNN's int8 kernels, in every entry point, from activation ranges that
        :func:`~rdn_kornia.models.int8.calibrate_int8` measured (:mod:`rdn_kornia.models.int8`).

        The weights must be folded (:func:`~rdn_kornia.models.optimize_for_inference`); they are packed now, so a
        later change of them needs another call. ``None`` goes back to float.

        Raises:
            Int8Unsupported: this machine has no oneDNN int8 convolutions.
            ValueError: BatchNorm not folded, not one range a convolution but the last, or a compiled FEN.
        """
        from .int8 import pack

        if ranges is None:
            self.int8_ranges, self._int8_layers = None, {}
            return
        if self._compiled:
            raise ValueError("FEN is compiled: int8 and compile are either-or (build a FEN without compile)")
        ranges = tuple((float(low), float(high)) for low, high in ranges)
        self._int8_layers = {step: pack(self, ranges, step == LATTICE_STRIDE) for step in (1, LATTICE_STRIDE)}
        self.int8_ranges = ranges

    def _int8(self, image: torch.Tensor, step: int) -> torch.Tensor:
        """FEN in int8 on the lattice of ``step``, not yet normalised."""
        from .int8 import pack, run

        if step not in self._int8_layers:  # a copy: packed again from its own weights
            self._int8_layers[step] = pack(self, self.int8_ranges, step == LATTICE_STRIDE)
        return run(self._int8_layers[step], self._standardize(image))

    def _runs_int8(self, image: torch.Tensor) -> bool:
        """Whether ``image`` goes through the int8 net: quantized, in eval mode, without gradients, on the CPU."""
        quantized = self.int8_ranges is not None and image.device.type == "cpu"
        return quantized and not self.training and not torch.is_grad_enabled()

    def __getstate__(self) -> dict:
        """A copy or a pickle runs eager, as after ``nn.Module.compile``: the compiled nets are bound to this FEN.
        An int8 FEN stays int8: it packs its own weights again at its first call."""
        return {**super().__getstate__(), "_compiled": {}, "_int8_layers": {}}

    def _evaluate(self, image: torch.Tensor, step: int, box: tuple[int, int, int, int] | None = None) -> torch.Tensor:
        if image.shape[1] == 1:
            image = image.expand(-1, 3, -1, -1)
        height, width = image.shape[-2:]
        net = self._compiled.get(step) or (self._describe if step == 1 else self._describe_lattice)
        tile = None if self.training else self.tile_size
        if box is None and (tile is None or max(height, width) <= tile):
            return net(image)
        return self._describe_tiled(image, net, step, box or (0, height, 0, width), tile or max(height, width))

    def _standardize(self, image: torch.Tensor) -> torch.Tensor:
        """The image in ImageNet's statistics, as R2D2 reads it."""
        return (image - self.rgb_mean) / self.rgb_std

    def _describe(self, image: torch.Tensor) -> torch.Tensor:
        if self._runs_int8(image):
            return _normalize(self._int8(image, 1))
        return _normalize(self.ops(self._standardize(image)))

    def _describe_lattice(self, image: torch.Tensor) -> torch.Tensor:
        batch, _, height, width = image.shape
        rows, columns = _lattice_count(height, LATTICE_STRIDE), _lattice_count(width, LATTICE_STRIDE)
        if rows == 0 or columns == 0:
            return image.new_zeros(batch, self.dim, rows, columns)
        if self._runs_int8(image):
            return _normalize(self._int8(image, LATTICE_STRIDE))
        *_, features = self.lattice_layers(image)
        return _normalize(features)

    def lattice_layers(self, image: torch.Tensor) -> Iterator[torch.Tensor]:
        r"""Each convolution's output on its lattice (after its BatchNorm and ReLU) in float, :math:`(B, C_i, H_i,
        W_i)`, the last :math:`(B, dim, H_g, W_g)` before the normalisation: what :meth:`lattice` computes, layer
        by layer (int8 calibration reads them)."""
        rows, columns = _lattice_count(image.shape[-2], LATTICE_STRIDE), _lattice_count(image.shape[-1], LATTICE_STRIDE)
        features = self._standardize(image)
        convs = iter(_LATTICE_CONVS)
        first = True
        for module in self.ops:
            if not isinstance(module, nn.Conv2d):
                features = module(features)
                continue
            if not first:  # the previous convolution's output, after the modules that follow it
                yield features
            first = False
            stride, padding, dilation, crop = next(convs)
            if isinstance(module, OneDNNConv):
                features = module.convolve(features, stride, padding, dilation)
            else:
                features = F.conv2d(features, module.weight, module.bias, stride, padding, dilation)
            if crop:  # a contiguous map: the next convs run faster on it than on the strided view
                layout = torch.channels_last if is_channels_last(features) else torch.contiguous_format
                features = features[..., 1 : rows + 1, 1 : columns + 1].contiguous(memory_format=layout)
        yield features

    def _describe_tiled(
        self, image: torch.Tensor, net: Callable, step: int, box: tuple[int, int, int, int], tile: int
    ) -> torch.Tensor:
        """``net``'s output on the lattice of ``step`` (pixels ``step * n + step // 2``) inside ``box``, by tiles."""
        # zero padding at a tile's edge reaches at most half the receptive field into the tile's output; margins and
        # tiles in whole lattice steps keep each tile's lattice on the image's
        margin = -(-(self.receptive_field // 2) // step) * step
        tile = -(-tile // step) * step
        batch, _, height, width = image.shape
        top, bottom, left, right = box

        def span(start: int, stop: int, size: int, first: int) -> tuple[slice, slice, slice]:
            """For pixels [start, stop): the image crop with its margin, the entries of its output and of ours."""
            c0, c1 = max(start - margin, 0), min(stop + margin, size)
            a, b = _lattice_count(start, step), _lattice_count(stop, step)
            return slice(c0, c1), slice(a - c0 // step, b - c0 // step), slice(a - first, b - first)

        output = None
        row0, column0 = _lattice_count(top, step), _lattice_count(left, step)
        shape = (_lattice_count(bottom, step) - row0, _lattice_count(right, step) - column0)
        for y in range(top, bottom, tile):
            crop_rows, rows, output_rows = span(y, min(y + tile, bottom), height, row0)
            for x in range(left, right, tile):
                crop_columns, columns, output_columns = span(x, min(x + tile, right), width, column0)
                features = net(image[..., crop_rows, crop_columns])
                if output is None:  # in the tiles' layout: a channels-last net copies rows, not strided pixels
                    layout = torch.channels_last if is_channels_last(features) else torch.contiguous_format
                    like = {"dtype": features.dtype, "device": features.device}
                    output = torch.empty(batch, self.dim, *shape, memory_format=layout, **like)
                output[..., output_rows, output_columns] = features[..., rows, columns]
        return image.new_zeros(batch, self.dim, *shape) if output is None else output


def _lattice_count(size: int, step: int) -> int:
    """How many pixels ``step * n + step // 2`` lie below ``size``."""
    return max(0, (size - step // 2 + step - 1) // step)


def _normalize(features: torch.Tensor) -> torch.Tensor:
    if features.requires_grad:
        return F.normalize(features, dim=1)
    # F.normalize's formula in place: no second full-resolution map to allocate (and page in) at inference
    return features.div_(torch.linalg.vector_norm(features, dim=1, keepdim=True).clamp_min_(1e-12))


class OneDNNConv(nn.Conv2d):
    """A convolution that, without gradients on the CPU, runs as one oneDNN primitive
    (``mkldnn::_convolution_pointwise``): the same kernel for any number of torch threads, so the same bits whatever
    :func:`~rdn_kornia.cpu.load_adapted_threads` chooses (``F.conv2d`` takes another kernel with one thread than
    with two, whose float sums round otherwise). :func:`~rdn_kornia.models.optimize_for_inference` makes every
    convolution of a network one (:class:`ConvReLU` where a ReLU follows). Under autocast it computes in the autocast
    dtype, as ``conv2d`` would. Elsewhere ``conv2d``.
    """

    #: the primitive's post-op: ``"none"``, or ``"relu"`` in :class:`ConvReLU`
    activation: str = "none"

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        return self.convolve(features, self.stride, self.padding, self.dilation)

    def convolve(
        self, features: torch.Tensor, stride: int | tuple, padding: int | tuple, dilation: int | tuple
    ) -> torch.Tensor:
        """This layer with another ``stride``, ``padding`` and ``dilation`` (FEN's lattice)."""
        tracing = torch.jit.is_tracing() or torch.compiler.is_compiling()  # export and compile see plain ops
        fused = features.device.type == "cpu" and torch.backends.mkldnn.is_available() and not torch.is_grad_enabled()
        fused = fused and not tracing
        dtype = torch.get_autocast_dtype("cpu") if torch.is_autocast_enabled("cpu") else features.dtype
        if not fused or dtype not in (torch.float32, torch.bfloat16):
            output = F.conv2d(features, self.weight, self.bias, stride, padding, dilation, self.groups)
            # in place, as the nn.ReLU(inplace=True) it replaces (ONNX's shape solver fails on an out-of-place one)
            return output.relu_() if self.activation == "relu" else output
        bias = None if self.bias is None else self.bias.to(dtype)
        pairs = [list(value) if isinstance(value, tuple) else [value, value] for value in (padding, stride, dilation)]
        return torch.ops.mkldnn._convolution_pointwise(
            features.to(dtype), self.weight.to(dtype), bias, *pairs, self.groups, self.activation, [], ""
        )


class ConvReLU(OneDNNConv):
    """A convolution and the ReLU after it, one oneDNN primitive as :class:`OneDNNConv`
    (:func:`~rdn_kornia.models.fuse_conv_relu` makes them one module): no second pass over the output and one
    parallel region instead of two, the kernel inductor fuses them into. Elsewhere ``conv2d`` then ReLU.
    """

    activation = "relu"


def lattice_samples(dense: torch.Tensor) -> torch.Tensor:
    """A map's pixels on the stride-4 lattice (``4 i + 2``), :math:`(..., H_g, W_g)` of :math:`(..., H, W)`: a view,
    in the order of ``grid_points(H, W, 4)`` and :meth:`FEN.lattice`."""
    half = LATTICE_STRIDE // 2
    return dense[..., half::LATTICE_STRIDE, half::LATTICE_STRIDE]


def is_channels_last(tensor: torch.Tensor) -> bool:
    """Whether a :math:`(B, C, H, W)` tensor is stored channels-last (and not also in the default layout)."""
    return tensor.is_contiguous(memory_format=torch.channels_last) and not tensor.is_contiguous()


def load_r2d2_weights(fen: FEN, path: str | Path) -> FEN:
    """Initialise ``fen`` in place from an R2D2 checkpoint file such as ``r2d2_WASF_N16.pt``.

    The file is a dict ``{'net': str, 'state_dict': {'module.ops.N.weight', ...}}``. The ``module.`` prefix is
    stripped, the reliability / repeatability heads (``clf``, ``sal``) are skipped; any other missing or unexpected
    key, or a shape that does not fit ``fen`` (e.g. another ``mchan``), is refused.

    Raises:
        FileNotFoundError: ``path`` does not exist.
        ValueError: the file is not an R2D2 checkpoint or does not fit ``fen``; the message names the keys.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"R2D2 checkpoint not found: {path}")
    try:
        checkpoint = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as error:  # torch raises several types for corrupt / non-tensor files
        raise ValueError(f"cannot read R2D2 checkpoint {path}: {error}") from error
    if not isinstance(checkpoint, dict) or not isinstance(checkpoint.get("state_dict"), dict):
        raise ValueError(f"{path} is not an R2D2 checkpoint: expected a dict with a 'state_dict' entry")
    state = {key.removeprefix("module."): value for key, value in checkpoint["state_dict"].items()}
    state = {key: value for key, value in state.items() if not key.startswith(_R2D2_HEADS)}
    expected = fen.state_dict()
    missing = sorted(set(expected) - set(state))
    unexpected = sorted(set(state) - set(expected))
    wrong_shape = [
        f"{key}: file {tuple(state[key].shape)} vs FEN {tuple(expected[key].shape)}"
        for key in sorted(set(state) & set(expected))
        if state[key].shape != expected[key].shape
    ]
    problems = []
    if missing:
        problems.append(f"missing keys {missing}")
    if unexpected:
        problems.append(f"unexpected keys {unexpected}")
    if wrong_shape:
        problems.append(f"wrong shapes ({', '.join(wrong_shape)}); is mchan={fen.mchan} right?")
    if problems:
        raise ValueError(f"R2D2 checkpoint {path} does not fit FEN: " + "; ".join(problems))
    fen.load_state_dict(state)
    return fen


@torch.no_grad()
def widen_fen(narrow: FEN, wide: FEN, noise: float = 1e-3) -> FEN:
    """Initialise the wider ``wide`` in place from ``narrow`` so that it computes the same function (Net2Net).

    Each hidden channel of ``narrow`` is repeated ``wide.mchan / narrow.mchan`` times (filters, biases and BatchNorm
    statistics), and the next convolution reads the copies with its weights divided by their number, so the output is
    unchanged. ``noise`` (relative to each weight tensor's standard deviation) is added to the copies' filters so that
    training can tell them apart (0: the exact function).

    Raises:
        ValueError: ``wide.mchan`` is not a multiple of ``narrow.mchan``, or the output sizes differ.
    """
    if wide.mchan % narrow.mchan or wide.dim != narrow.dim:
        raise ValueError(
            f"cannot widen FEN(mchan={narrow.mchan}, dim={narrow.dim}) into FEN(mchan={wide.mchan}, dim={wide.dim}): "
            "mchan must be a multiple and dim equal"
        )
    copies = wide.mchan // narrow.mchan
    convs = [(a, b) for a, b in zip(narrow.ops, wide.ops) if isinstance(a, nn.Conv2d)]
    norms = [(a, b) for a, b in zip(narrow.ops, wide.ops) if isinstance(a, nn.BatchNorm2d)]
    for index, (source, target) in enumerate(convs):
        weight = source.weight
        if index > 0:  # the inputs are the previous layer's copies: each reads 1 / copies of the weight
            weight = weight.repeat(1, copies, 1, 1) / copies
        last = index == len(convs) - 1
        weight, bias = (weight, source.bias) if last else (weight.repeat(copies, 1, 1, 1), source.bias.repeat(copies))
        if not last and noise > 0:
            weight = weight + noise * weight.std() * torch.randn_like(weight)
        target.weight.copy_(weight)
        target.bias.copy_(bias)
    for source, target in norms:
        repeat = target.num_features // source.num_features
        target.running_mean.copy_(source.running_mean.repeat(repeat))
        target.running_var.copy_(source.running_var.repeat(repeat))
        target.num_batches_tracked.copy_(source.num_batches_tracked)
    return wide
