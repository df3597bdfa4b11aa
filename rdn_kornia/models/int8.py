"""FEN in int8 on oneDNN: calibration of the activation ranges, packing of the weights, the int8 nets.

Every convolution of FEN but the first, in both its nets (every pixel: :meth:`FEN.forward
<rdn_kornia.models.FEN.forward>` and ``region``; the stride-4 grid: ``lattice``), runs on oneDNN's int8 kernels
(``onednn::qconv2d_pointwise``, on plain ``uint8`` / ``int8`` tensors; AVX2, AVX-512 VNNI or AMX, as oneDNN finds
them and ``ONEDNN_MAX_CPU_ISA`` allows):

- weights: symmetric, one scale per output channel, on 7 bits (its largest absolute weight maps to 63): without
  VNNI (AVX2, AVX-512 before Cascade Lake) oneDNN sums pairs of ``uint8 x int8`` products in 16 bits, which 7-bit
  weights never saturate, so no x86 CPU loses precision there;
- activations: ``uint8`` with one scale and zero point per layer, from the range that :func:`calibrate_int8`
  measured on images (the ``quantile`` and ``1 - quantile`` of the layer's outputs, widened to hold 0), so the zero
  padding of every convolution stays an exact 0;
- the first convolution stays float32: with 27 weights an output channel it has the least room for rounding (in
  int8, on the 8-bit image with ImageNet's standardisation folded into its weights, the default's lattice
  descriptors fell to a mean cosine of 0.971 with float32's, from 0.998). Its ReLU output, scaled to the second
  layer's input, is rounded into ``uint8``, in strips of rows on large images (:func:`first_layer`);
- the last convolution returns float32, which FEN then normalises.

The descriptors differ from float32 ones by rounding (``tests/models/test_int8.py`` bounds their cosine).
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from typing import NamedTuple

import torch
from torch import nn

from ..cpu import require_int8_support
from ..memory import MMAP_THRESHOLD_MAX
from .fen import _LATTICE_CONVS, FEN, LATTICE_STRIDE, ConvReLU, _lattice_count

__all__ = ["CALIBRATION_QUANTILE", "calibrate_int8", "first_layer", "pack", "run"]

#: the share of each layer's outputs that its calibrated range holds, at either end (:func:`calibrate_int8`)
CALIBRATION_QUANTILE = 0.9999
#: the largest weight magnitude: 7 bits, so that 255 * 63 * 2 fits the 16-bit pair sums of non-VNNI CPUs
_WEIGHT_MAX = 63
#: the most outputs a layer keeps for the quantiles (``torch.quantile``'s limit is 2**24), evenly strided
_QUANTILE_SAMPLES = 4_000_000
#: the float32 first layer's output computed at once where the whole one would pass glibc's
#: :data:`~rdn_kornia.memory.MMAP_THRESHOLD_MAX`, whose fresh pages on every call took longer than the convolution
#: itself: strips of rows this size reuse the heap
_STRIP_BYTES = 16 * 2**20


class _FirstLayer(NamedTuple):
    """The float32 first convolution, its output in units of the second layer's ``uint8`` input."""

    weight: torch.Tensor  # channels-last, divided by the input scale of the second layer
    bias: torch.Tensor  # divided likewise, plus 0.5
    padding: list[int]


class _Layer(NamedTuple):
    """One packed int8 convolution."""

    weight: torch.Tensor  # packed by onednn::qconv_prepack
    weight_scales: torch.Tensor  # (C_out,) float32
    weight_zero_points: torch.Tensor  # (C_out,) int64 zeros
    bias: torch.Tensor  # (C_out,) float32
    stride: list[int]
    padding: list[int]
    dilation: list[int]
    crop: bool
    input_scale: float
    input_zero_point: int
    output_scale: float  # 1 for the float32 output of the last layer
    output_zero_point: int
    output_dtype: torch.dtype | None  # None: uint8
    attr: str  # "relu" or "none"


def _convolutions(fen: FEN) -> list[tuple[nn.Conv2d, bool]]:
    """FEN's convolutions with whether a ReLU follows each; BatchNorm must be folded."""
    if any(isinstance(module, nn.BatchNorm2d) for module in fen.ops):
        raise ValueError(
            "int8 needs FEN's BatchNorm folded into its convolutions: quantize the network that "
            "rdn_kornia.models.optimize_for_inference returns"
        )
    convs: list[tuple[nn.Conv2d, bool]] = []
    for module in fen.ops:
        if isinstance(module, nn.Conv2d):
            convs.append((module, isinstance(module, ConvReLU)))
        elif isinstance(module, nn.ReLU) and convs:
            convs[-1] = (convs[-1][0], True)
    return convs


def _quantization(low: float, high: float) -> tuple[float, int]:
    """The ``uint8`` scale and zero point of the range ``[low, high]`` widened to hold 0 (0 stays exact)."""
    low, high = min(low, 0.0), max(high, 0.0)
    scale = max(high - low, 1e-8) / 255
    return scale, int(round(-low / scale))


@torch.no_grad()
def calibrate_int8(
    fen: FEN, images: Iterable[torch.Tensor], quantile: float = CALIBRATION_QUANTILE
) -> tuple[tuple[float, float], ...]:
    """The activation ranges of :meth:`FEN.quantize`: for each convolution but the last, the ``1 - quantile`` and
    ``quantile`` of its outputs on the lattice of ``images``, as ``(low, high)``.

    Args:
        fen: the float network, in eval mode.
        images: :math:`(B, 3, H, W)` or :math:`(B, 1, H, W)` in [0, 1], photos like those it will describe.
        quantile: the share of outputs each range holds, at either end.

    Raises:
        ValueError: no images, a quantile outside (0.5, 1], or a FEN in training mode.
    """
    if not 0.5 < quantile <= 1:
        raise ValueError(f"quantile must be in (0.5, 1], got {quantile}")
    if fen.training:
        raise ValueError("calibrate_int8 needs FEN in eval mode (BatchNorm's running statistics): call fen.eval()")
    outputs: list[list[torch.Tensor]] | None = None
    for image in images:
        image = image.float()
        if image.shape[1] == 1:
            image = image.expand(-1, 3, -1, -1)
        layers = list(fen.lattice_layers(image))[:-1]
        outputs = [[] for _ in layers] if outputs is None else outputs
        for kept, layer in zip(outputs, layers):
            kept.append(layer.flatten())
    if outputs is None:
        raise ValueError("calibrate_int8 needs at least one image")
    ranges = []
    probabilities = torch.tensor([1 - quantile, quantile], dtype=torch.float64)
    for kept in outputs:
        values = torch.cat(kept)
        values = values[:: max(1, values.numel() // _QUANTILE_SAMPLES)].double()
        low, high = torch.quantile(values, probabilities).tolist()
        ranges.append((low, high))
    return tuple(ranges)


@torch.no_grad()
def pack(fen: FEN, ranges: Sequence[tuple[float, float]], lattice: bool) -> list[_FirstLayer | _Layer]:
    """FEN's convolutions packed for :func:`run`, of the net at every pixel or (``lattice``) on the stride-4 grid:
    the first in float32 (its output scaled to the second's ``uint8`` input, plus 0.5 so that truncation rounds), the
    others in int8.

    Raises:
        Int8Unsupported: see :func:`~rdn_kornia.cpu.require_int8_support`.
        ValueError: BatchNorm not folded, or not one range a convolution but the last.
    """
    convs = _convolutions(fen)
    if len(ranges) != len(convs) - 1:
        raise ValueError(
            f"int8 needs one activation range per convolution but the last: {len(convs) - 1}, got {len(ranges)}"
        )
    if not convs[0][1] or ranges[0][0] < 0:
        raise ValueError(
            "int8 needs a ReLU after FEN's first convolution and its range to start at 0 (its rounding into uint8 "
            f"relies on both), got the range {tuple(ranges[0])}"
        )
    first, _ = convs[0]
    if first.stride != (1, 1) or first.dilation != (1, 1) or 2 * first.padding[0] != first.kernel_size[0] - 1:
        raise ValueError(
            "int8 needs FEN's first convolution to keep the image's size (stride 1, dilation 1, padding of half its "
            f"kernel: its strips of rows rely on it), got {first}"
        )
    require_int8_support()
    quantizations = [_quantization(low, high) for low, high in ranges]
    scale = quantizations[0][0]

    def geometry(index: int) -> tuple[int, int, int, bool]:
        """(stride, padding, dilation, crop) of convolution ``index`` in this net."""
        if lattice:
            return _LATTICE_CONVS[index]
        conv = convs[index][0]
        return conv.stride[0], conv.padding[0], conv.dilation[0], False

    layers: list = [
        _FirstLayer(
            (first.weight.float() / scale).contiguous(memory_format=torch.channels_last),
            first.bias.float() / scale + 0.5,
            [geometry(0)[1]] * 2,
        )
    ]
    for index in range(1, len(convs)):
        conv, relu = convs[index]
        stride, padding, dilation, crop = geometry(index)
        weight = conv.weight.float()
        weight_scales = (weight.abs().amax(dim=(1, 2, 3)) / _WEIGHT_MAX).clamp_min(1e-12)
        weight_int8 = (weight / weight_scales.view(-1, 1, 1, 1)).round().clamp(-_WEIGHT_MAX, _WEIGHT_MAX)
        weight_int8 = weight_int8.to(torch.int8)
        input_scale, input_zero_point = quantizations[index - 1]
        last = index == len(convs) - 1
        output_scale, output_zero_point = (1.0, 0) if last else quantizations[index]
        pairs = [stride, stride], [padding, padding], [dilation, dilation]
        packed = torch.ops.onednn.qconv_prepack(
            weight_int8, weight_scales, input_scale, input_zero_point, *pairs, 1, None
        )
        layers.append(
            _Layer(
                packed,
                weight_scales,
                torch.zeros(conv.out_channels, dtype=torch.long),
                conv.bias.float(),
                *pairs,
                crop,
                input_scale,
                input_zero_point,
                output_scale,
                output_zero_point,
                torch.float32 if last else None,
                "relu" if relu else "none",
            )
        )
    return layers


def run(layers: list[_FirstLayer | _Layer], features: torch.Tensor) -> torch.Tensor:
    """FEN's output, float32 and not yet normalised, of a normalised image :math:`(B, 3, H, W)` through
    :func:`pack`'s layers, on the CPU: :math:`(B, C, H, W)`, or :math:`(B, C, H_g, W_g)` for the lattice's (an image
    with at least one lattice point).

    Raises:
        ValueError: a tensor on another device.
    """
    if features.device.type != "cpu":
        raise ValueError(f"int8 FEN runs on the CPU only, got an image on {features.device}: quantize(None) first")
    rows, columns = (_lattice_count(size, LATTICE_STRIDE) for size in features.shape[-2:])
    quantized = first_layer(layers[0], features.float().contiguous(memory_format=torch.channels_last))
    for layer in layers[1:]:
        quantized = torch.ops.onednn.qconv2d_pointwise(
            quantized, layer.input_scale, layer.input_zero_point, layer.weight, layer.weight_scales,
            layer.weight_zero_points, layer.bias, layer.stride, layer.padding, layer.dilation, 1, layer.output_scale,
            layer.output_zero_point, layer.output_dtype, layer.attr, [], "",
        )  # fmt: skip
        if layer.crop:  # as FEN.lattice: output j is pixel 4 (j - 1) + 2
            quantized = quantized[..., 1 : rows + 1, 1 : columns + 1].contiguous(memory_format=torch.channels_last)
    return quantized


def first_layer(first: _FirstLayer, features: torch.Tensor) -> torch.Tensor:
    """:func:`pack`'s float32 first convolution of a channels-last image :math:`(B, 3, H, W)`, rounded into the
    second layer's ``uint8`` input :math:`(B, C, H, W)`, as :func:`run` runs it: in strips of rows of at most
    :data:`_STRIP_BYTES` of float32 output where the whole one would exceed
    :data:`~rdn_kornia.memory.MMAP_THRESHOLD_MAX` (the same sum at every pixel)."""
    batch, _, height, width = features.shape
    channels, _, kernel, _ = first.weight.shape
    if batch * channels * height * width * 4 <= MMAP_THRESHOLD_MAX:  # ReLU'd and + 0.5: truncation rounds to nearest
        return _first_convolution(first, features, first.padding).clamp_max_(255).to(torch.uint8)
    rows = max(1, _STRIP_BYTES // (batch * channels * width * 4))
    padding = first.padding[0]  # the rows' zero padding, written once; the columns' the convolution's own
    size = (batch, features.shape[1], height + 2 * padding, width)
    padded = torch.empty(size, dtype=features.dtype, memory_format=torch.channels_last)
    padded[..., :padding, :], padded[..., padding + height :, :] = 0, 0
    padded[..., padding : padding + height, :] = features
    quantized = torch.empty(batch, channels, height, width, dtype=torch.uint8, memory_format=torch.channels_last)
    for top in range(0, height, rows):
        bottom = min(top + rows, height)
        strip = _first_convolution(first, padded[..., top : bottom + kernel - 1, :], [0, first.padding[1]])
        quantized[..., top:bottom, :] = strip.clamp_max_(255)
    return quantized


def _first_convolution(first: _FirstLayer, features: torch.Tensor, padding: list[int]) -> torch.Tensor:
    """:func:`pack`'s float32 first layer (its ReLU fused) with this ``padding``."""
    return torch.ops.mkldnn._convolution_pointwise(
        features, first.weight, first.bias, padding, [1, 1], [1, 1], 1, "relu", [], ""
    )
