"""FEN, the feature extraction network: R2D2's ``Quad_L2Net`` at full resolution (low-level 128-D descriptors)."""

from __future__ import annotations

from pathlib import Path

import torch
import torch.nn.functional as F
from torch import nn

__all__ = ["FEN", "load_r2d2_weights"]

# ImageNet statistics, as R2D2 normalises its input.
_RGB_MEAN = (0.485, 0.456, 0.406)
_RGB_STD = (0.229, 0.224, 0.225)
_R2D2_HEADS = ("clf.", "sal.")


class FEN(nn.Module):
    r"""Full-resolution L2-Net: every "stride 2" of L2-Net becomes a doubling of the dilation that follows.

    The layers sit at R2D2's ``ops`` indices (conv, BN without affine, ReLU; the last 8x8 conv replaced by three
    2x2 dilated convs), so an R2D2 checkpoint loads with :func:`load_r2d2_weights`. The output is L2-normalised per
    pixel, as R2D2's descriptor. Receptive field: 51 px.

    In eval mode an image larger than ``tile_size`` is processed in tiles that overlap by half the receptive field
    (25 px), which bounds the activation memory by the tile and gives the same output as the whole image at once.

    Args:
        mchan: width multiplier; 4 is R2D2's and the paper's.
        dim: output descriptor size.
        tile_size: the side of the tiles (without overlap) in eval mode; ``None`` never tiles.

    Shape:
        - Input: :math:`(B, 3, H, W)` RGB or :math:`(B, 1, H, W)` grey, float in [0, 1].
        - Output: :math:`(B, dim, H, W)`.

    Example:
        >>> FEN(mchan=1)(torch.rand(1, 3, 33, 20)).shape
        torch.Size([1, 128, 33, 20])
    """

    receptive_field: int = 51

    def __init__(self, mchan: int = 4, dim: int = 128, tile_size: int | None = 1024) -> None:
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

    def forward(self, image: torch.Tensor) -> torch.Tensor:
        if image.shape[1] == 1:
            image = image.expand(-1, 3, -1, -1)
        height, width = image.shape[-2:]
        if self.training or self.tile_size is None or max(height, width) <= self.tile_size:
            return self._describe(image)
        return self._describe_tiled(image, self.tile_size)

    def _describe(self, image: torch.Tensor) -> torch.Tensor:
        features = self.ops((image - self.rgb_mean) / self.rgb_std)
        if features.requires_grad:
            return F.normalize(features, dim=1)
        # F.normalize's formula in place: no second full-resolution map to allocate (and page in) at inference
        return features.div_(torch.linalg.vector_norm(features, dim=1, keepdim=True).clamp_min_(1e-12))

    def _describe_tiled(self, image: torch.Tensor, tile: int) -> torch.Tensor:
        # zero padding at a tile's edge reaches at most half the receptive field into the tile's output
        margin = self.receptive_field // 2
        batch, _, height, width = image.shape
        output = None
        for top in range(0, height, tile):
            for left in range(0, width, tile):
                bottom, right = min(top + tile, height), min(left + tile, width)
                y0, x0 = max(top - margin, 0), max(left - margin, 0)
                y1, x1 = min(bottom + margin, height), min(right + margin, width)
                features = self._describe(image[..., y0:y1, x0:x1])
                if output is None:  # in the tiles' layout: a channels-last net copies rows, not strided pixels
                    layout = torch.channels_last if is_channels_last(features) else torch.contiguous_format
                    like = {"dtype": features.dtype, "device": features.device}
                    output = torch.empty(batch, self.dim, height, width, memory_format=layout, **like)
                output[..., top:bottom, left:right] = features[..., top - y0 : bottom - y0, left - x0 : right - x0]
        return output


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
