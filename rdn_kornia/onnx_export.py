r"""ONNX export of the RDN descriptor network: descriptors at given keypoints, for onnxruntime and other runtimes.

The graph has two inputs and one or two outputs: the descriptors, the same values as
:meth:`~rdn_kornia.models.RDN.at_points`, and for weights that carry a matchability head (the shipped default does)
their scores:

- ``image``: :math:`(1, 3, H, W)` float32 RGB in [0, 1];
- ``keypoints``: :math:`(1, N, 2)` float32 ``(x, y)`` in pixels, kornia's convention (the top-left pixel centre is
  ``(0, 0)``); points outside the image take the border value;
- ``descriptors``: :math:`(1, N, 256)` float32, unit length;
- ``scores``: :math:`(1, N)` float32, the head's matchability probabilities at the pixels nearest the keypoints
  (:meth:`~rdn_kornia.models.RDN.matchability_at`: what :class:`~rdn_kornia.RDNFeature` returns as responses and
  ranks its grid by; keeping the best under a budget stays in Python).

``H``, ``W`` and ``N`` are dynamic axes (``dynamic=False`` fixes ``H`` and ``W``). BatchNorm is folded into the
convolutions, so the graph is inference only. Every keypoint is interpolated from its 4 bilinear neighbours (the
PyTorch CPU path skips neighbours of zero weight, a data-dependent branch that a static graph cannot hold; the values
are the same).

What stays in Python (or in the host application):

- the keypoints: RDN's detector is a grid, pixel ``stride * i + stride // 2`` (:func:`rdn_kornia.geometry.grid_points`;
  :class:`~rdn_kornia.feature.DenseGridDetector` for ``border`` and ``max_keypoints``, whose widened grids stay on
  the stride-4 lattice);
- reading and resizing the image, grey to RGB (repeat the channel), a batch of several images (one run per image),
  an empty keypoint set (``N = 0``), and the input checks of :func:`rdn_kornia.checks.check_image`;
- tiling: :class:`~rdn_kornia.models.FEN` tiles large images in Python; the graph never tiles, so its activation
  memory grows with ``H * W``;
- FEN only on the stride-4 grid (:meth:`~rdn_kornia.models.FEN.lattice`): the graph runs FEN at every pixel; for a
  lattice model (``RDN(lattice=True)``) it pools FEN's stride-4 samples, so the descriptors are the same;
- bfloat16 and int8: the graph computes in float32 whatever the descriptor's ``bf16`` and ``int8`` flags;
- matching (e.g. kornia's ``DescriptorMatcher("mnn")``, :func:`rdn_kornia.matching.descriptor_matcher`) and any
  refinement or geometric verification.

Example (needs the ``onnx`` extra: ``onnx``, ``onnxscript``, ``onnxruntime``)::

    import onnxruntime
    import torch
    from kornia.feature import DescriptorMatcher

    from rdn_kornia import RDNFeature
    from rdn_kornia.geometry import grid_points
    from rdn_kornia.onnx_export import export_onnx

    export_onnx(RDNFeature.from_pretrained(), "rdn.onnx")  # or: rdn-kornia export-onnx --output rdn.onnx
    session = onnxruntime.InferenceSession("rdn.onnx", providers=["CPUExecutionProvider"])

    def describe(image):  # (1, 3, H, W) in [0, 1] -> keypoints (N, 2), descriptors (N, 256)
        keypoints = grid_points(*image.shape[-2:], stride=4)
        inputs = {"image": image.numpy(), "keypoints": keypoints[None].numpy()}
        (descriptors,) = session.run(["descriptors"], inputs)  # and "scores", where the weights have a head
        return keypoints, torch.from_numpy(descriptors[0])

    (points0, descs0), (points1, descs1) = describe(image0), describe(image1)
    distances, index = DescriptorMatcher("mnn")(descs0, descs1)
    matches0, matches1 = points0[index[:, 0]], points1[index[:, 1]]
"""

from __future__ import annotations

import importlib.util
import json
import logging
import warnings
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import torch
import torch.nn.functional as F
from kornia.feature import LocalFeature
from torch import nn

from .feature import RDNDescriptor
from .files import atomic_output, refuse_existing
from .models import RDN, RDNMaps, optimize_for_inference
from .models.fen import LATTICE_STRIDE, lattice_samples

__all__ = ["INPUT_NAMES", "OUTPUT_NAMES", "SCORES_NAME", "export_onnx"]

INPUT_NAMES = ("image", "keypoints")
OUTPUT_NAMES = ("descriptors",)
#: the second output, of weights with a matchability head only
SCORES_NAME = "scores"
_REQUIRED = ("onnx", "onnxscript")
_MIN_OPSET = 18  # torch.onnx's exporter writes no lower opset (and GridSample needs 16)


def export_onnx(
    descriptor_or_feature: nn.Module,
    path: str | Path,
    height: int = 480,
    width: int = 640,
    *,
    dynamic: bool = True,
    opset: int | None = None,
    overwrite: bool = False,
) -> Path:
    """Write the ONNX graph ``(image, keypoints) -> descriptors`` (and ``scores`` where the network has a
    matchability head) of an RDN network to ``path`` (see the module).

    Args:
        descriptor_or_feature: an :class:`~rdn_kornia.RDNFeature` (or another kornia ``LocalFeature`` around an
            :class:`~rdn_kornia.RDNDescriptor`), an ``RDNDescriptor`` or an :class:`~rdn_kornia.models.RDN`; it is
            not modified (a BatchNorm-folded copy is exported).
        path: the ``.onnx`` file, written in one step (:func:`~rdn_kornia.files.atomic_output`), weights inside.
        height: image height of the example input, and of the graph when not ``dynamic``.
        width: image width, likewise.
        dynamic: ``H``, ``W`` and ``N`` dynamic; ``False`` fixes the image to ``height`` x ``width`` (``N`` stays
            dynamic).
        opset: the ONNX opset, at least 18; ``None`` is the exporter's default.
        overwrite: replace an existing ``path``.

    Returns:
        ``path``.

    Raises:
        FileExistsError: ``path`` exists and not ``overwrite``.
        ValueError: ``height`` or ``width`` below 2, or ``opset`` below 18.
        TypeError: the module holds no RDN.
        ImportError: ``onnx`` or ``onnxscript`` is not installed.
    """
    path = refuse_existing(path, overwrite)
    if height < 2 or width < 2:  # the exporter takes a size of 1 for a static one
        raise ValueError(f"height and width must be >= 2, got {height} x {width}")
    if opset is not None and opset < _MIN_OPSET:
        raise ValueError(f"opset must be >= {_MIN_OPSET} (the lowest the torch.onnx exporter writes), got {opset}")
    missing = [name for name in _REQUIRED if importlib.util.find_spec(name) is None]
    if missing:
        raise ImportError(f"ONNX export needs {', '.join(missing)}: pip install 'rdn-kornia[onnx]'")
    rdn = _find_rdn(descriptor_or_feature)
    image = torch.rand(1, 3, height, width)
    keypoints = torch.rand(1, 16, 2) * torch.tensor([width - 1.0, height - 1.0])  # N > 1: not a static size
    size = {2: torch.export.Dim("height"), 3: torch.export.Dim("width")} if dynamic else {}
    shapes = {"image": size, "keypoints": {1: torch.export.Dim("num_keypoints")}}  # in the order of the inputs
    with torch.no_grad(), _quiet_exporter():
        program = torch.onnx.export(
            _PointDescriber(rdn).eval(),
            (image, keypoints),
            input_names=list(INPUT_NAMES),
            output_names=[*OUTPUT_NAMES, *([SCORES_NAME] if rdn.matchability is not None else [])],
            opset_version=opset,
            dynamic_shapes=shapes,
            dynamo=True,
            verbose=False,
        )
    program.model.metadata_props["rdn_kornia.config"] = json.dumps(rdn.config)
    with atomic_output(path) as partial:
        program.save(partial, external_data=False)
    return path


@contextmanager
def _quiet_exporter() -> Iterator[None]:
    """Mute the exporter's notes that concern neither RDN nor the user (torchvision's ops, torch's own deprecations)."""
    logger = logging.getLogger("torch.onnx._internal.exporter._registration")
    level = logger.level
    logger.setLevel(logging.ERROR)
    try:
        with warnings.catch_warnings():
            warnings.filterwarnings("ignore", message=".*LeafSpec", category=FutureWarning)
            yield
    finally:
        logger.setLevel(level)


def _find_rdn(module: nn.Module) -> RDN:
    if isinstance(module, LocalFeature):
        module = module.descriptor
    if isinstance(module, RDNDescriptor):
        module = module.rdn
    if not isinstance(module, RDN):
        raise TypeError(f"export_onnx needs an RDNFeature, RDNDescriptor or RDN, got {type(module).__name__}")
    return module


class _PointDescriber(nn.Module):
    """:meth:`RDN.at_points` as one static graph: no tiling, pooling without data-dependent shapes, 4 neighbours;
    with a matchability head also :meth:`RDN.matchability_at` at the points.

    Holds a BatchNorm-folded copy of ``rdn``.
    """

    def __init__(self, rdn: RDN) -> None:
        super().__init__()
        self.rdn = optimize_for_inference(rdn).cpu()
        self.rdn.fen.tile_size = None
        self.rdn.fen.quantize(None)  # the graph in float32: oneDNN's int8 kernels are not ONNX operators

    def forward(self, image: torch.Tensor, keypoints: torch.Tensor) -> torch.Tensor | tuple[torch.Tensor, torch.Tensor]:
        d_low = self.rdn.fen(image)
        # HFFM's cells pooled directly (its pool() reuses finer cell sums, which ties the sizes in ways the exporter
        # cannot solve); the same means. A lattice model pools the stride-4 grid samples of the dense FEN.
        hffm = self.rdn.hffm
        if hffm.lattice:
            height, width = image.shape[-2:]
            samples = lattice_samples(d_low)
            cells = []
            for size in hffm.pool_sizes:
                means = F.avg_pool2d(samples, size // LATTICE_STRIDE, size // LATTICE_STRIDE, ceil_mode=True)
                rows, columns = (
                    (height + size - 1) // size - means.shape[-2],
                    (width + size - 1) // size - means.shape[-1],
                )
                cells.append(F.pad(means, (0, columns, 0, rows), mode="replicate"))  # a sample-less last cell
        else:
            cells = [F.avg_pool2d(d_low, size, size, ceil_mode=True) for size in hffm.pool_sizes]
        maps = RDNMaps(d_low, tuple(branch(means) for means, branch in zip(cells, hffm.branches)))
        descriptors = self.rdn.describe(maps, keypoints, all_neighbours=True)
        if self.rdn.matchability is None:
            return descriptors
        return descriptors, self.rdn.matchability_at(maps, keypoints)
