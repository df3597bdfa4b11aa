"""Inference speed-ups that keep the descriptors: BatchNorm folded into convolutions, each ReLU fused with its
convolution, every convolution on one oneDNN primitive (the same bits for any number of threads), channels-last
memory, and optionally FEN compiled by inductor with frozen weights."""

from __future__ import annotations

import copy

import torch
from torch import nn

from ..cpu import require_compile_support
from .fen import FEN, ConvReLU, OneDNNConv

__all__ = ["fold_batch_norm", "fuse_conv_relu", "onednn_convolutions", "optimize_for_inference"]


@torch.no_grad()
def _fold(conv: nn.Conv2d, norm: nn.BatchNorm2d) -> None:
    """Fold eval-mode ``norm`` into the preceding ``conv`` in place: ``norm(conv(x)) == conv'(x)``."""
    scale = torch.rsqrt(norm.running_var + norm.eps)
    shift = -norm.running_mean * scale
    if norm.affine:
        scale, shift = scale * norm.weight, shift * norm.weight + norm.bias
    bias = conv.bias if conv.bias is not None else torch.zeros_like(norm.running_mean)
    conv.weight.mul_(scale.view(-1, 1, 1, 1))
    conv.bias = nn.Parameter(bias * scale + shift)


def fold_batch_norm(module: nn.Module) -> nn.Module:
    """Fold every BatchNorm that directly follows a convolution in an ``nn.Sequential`` into it, in place.

    The BatchNorm becomes ``nn.Identity`` (same indices, so the structure reads the same); outputs equal those of
    the module in eval mode, to float rounding. Only for inference: the folded module has no BatchNorm to train.
    """
    for sequence in [m for m in module.modules() if isinstance(m, nn.Sequential)]:
        children = list(sequence.named_children())
        for (_, first), (name, second) in zip(children, children[1:]):
            if isinstance(first, nn.Conv2d) and isinstance(second, nn.BatchNorm2d):
                _fold(first, second)
                setattr(sequence, name, nn.Identity())
    return module


def _plain(module: nn.Module) -> bool:
    """Whether ``module`` is a plain ``nn.Conv2d`` that a :class:`~rdn_kornia.models.fen.OneDNNConv` can replace
    (zero padding given in pixels: oneDNN's primitive knows neither other padding modes nor ``"same"``)."""
    return type(module) is nn.Conv2d and module.padding_mode == "zeros" and not isinstance(module.padding, str)


def _onednn(conv: nn.Conv2d, kind: type[OneDNNConv]) -> OneDNNConv:
    """``conv`` as a ``kind`` that holds the same parameters (the same state dict)."""
    onednn = kind(
        conv.in_channels, conv.out_channels, conv.kernel_size, conv.stride, conv.padding, conv.dilation,
        conv.groups, conv.bias is not None, device="meta",
    )  # fmt: skip
    onednn.weight, onednn.bias = conv.weight, conv.bias
    return onednn


def fuse_conv_relu(module: nn.Module) -> nn.Module:
    """Make every convolution of an ``nn.Sequential`` that a ReLU follows (directly or after the ``nn.Identity`` of
    a folded BatchNorm) a :class:`~rdn_kornia.models.fen.ConvReLU`, in place; that ReLU becomes ``nn.Identity``.

    The parameters stay where they were (the same state dict); outputs equal the module's to float rounding.
    """
    for sequence in [m for m in module.modules() if isinstance(m, nn.Sequential)]:
        children = list(sequence.named_children())
        for index, (name, conv) in enumerate(children):
            if not _plain(conv):
                continue
            following = [child for _, child in children[index + 1 :]]
            after = next((child for child in following if not isinstance(child, nn.Identity)), None)
            if not isinstance(after, nn.ReLU):
                continue
            setattr(sequence, name, _onednn(conv, ConvReLU))
            relu_name = children[index + 1 + following.index(after)][0]
            setattr(sequence, relu_name, nn.Identity())
    return module


def onednn_convolutions(module: nn.Module, skip: tuple[type[nn.Module], ...] = ()) -> nn.Module:
    """Make every plain ``nn.Conv2d`` inside ``module`` (zero padding in pixels), but those inside modules of the
    types ``skip`` (``module`` itself included), a :class:`~rdn_kornia.models.fen.OneDNNConv` holding the same
    parameters, in place: the same outputs to float rounding, and the same bits for any number of threads."""
    if isinstance(module, skip):
        return module
    for name, child in module.named_children():
        if _plain(child):
            setattr(module, name, _onednn(child, OneDNNConv))
        else:
            onednn_convolutions(child, skip)
    return module


def optimize_for_inference(module: nn.Module, compile: bool = False) -> nn.Module:
    """An eval-mode copy of ``module`` with BatchNorm folded, each ReLU fused with its convolution (eager only), every
    convolution a :class:`~rdn_kornia.models.fen.OneDNNConv` (FEN's left to inductor when compiled) and channels-last
    weights (faster oneDNN convolutions).

    The descriptors stay equal to the plain module's to float tolerance (a test).

    Args:
        module: a network holding :class:`FEN` modules (or one itself), e.g. :class:`~rdn_kornia.models.RDN`.
        compile: also compile every FEN with ``torch.compile`` and inductor's weight freezing (fused
            convolution epilogues, prepacked weights). Each new image size compiles once (seconds; a C++ compiler
            is needed); worth it when many images of few sizes follow. Takes effect under ``torch.no_grad()`` or
            ``torch.inference_mode()``. Refused where :func:`~rdn_kornia.cpu.compile_supported` is false.

    Raises:
        CompileUnsupported: ``compile=True`` where inductor's compiled FEN gives wrong descriptors.
    """
    if compile:
        require_compile_support()
    optimized = fold_batch_norm(copy.deepcopy(module).eval()).to(memory_format=torch.channels_last)
    if compile:  # inductor fuses each convolution and its ReLU itself, from plain convolutions
        for fen in [m for m in optimized.modules() if isinstance(m, FEN)]:
            fen.compile(options={"freezing": True})
        return onednn_convolutions(optimized, skip=(FEN,))
    return onednn_convolutions(fuse_conv_relu(optimized))
