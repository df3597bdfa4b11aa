"""How far onnxruntime's descriptors lie from PyTorch's, for shipped weights, at grid and sub-pixel points.

    python benchmarks/onnx_parity.py                              # the shipped default
    python benchmarks/onnx_parity.py --weights realphoto_m1 builtin --sizes 64x96 480x640

Each weight is exported once (``rdn_kornia.onnx_export.export_onnx`` at the first size) and run in onnxruntime at
every size, through the dynamic axes, on a random image: once at the stride-4 grid points, once at 300 random
sub-pixel points. The reference is the float32 PyTorch network with its BatchNorm layers (``load_rdn``), so the
folding is measured too. Printed: the largest absolute difference of any descriptor entry, and of any matchability
score for weights with a head (``-`` without one).
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import torch
from bench_common import parse_size

from rdn_kornia import RDNFeature
from rdn_kornia.geometry import grid_points
from rdn_kornia.weights import DEFAULT_WEIGHTS, PRETRAINED, load_rdn


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--weights", nargs="+", default=[DEFAULT_WEIGHTS], choices=sorted(PRETRAINED))
    parser.add_argument("--sizes", nargs="+", type=parse_size, default=[(64, 96), (45, 70), (240, 320)])
    args = parser.parse_args()
    try:
        import onnxruntime
    except ImportError:
        raise SystemExit("onnxruntime is missing: pip install -e '.[onnx]'") from None
    from rdn_kornia.onnx_export import export_onnx

    torch.manual_seed(0)
    print("| weights | size | points | max abs difference | scores: max abs difference |\n|---|---|---|---|---|")
    for weights in args.weights:
        with tempfile.TemporaryDirectory() as folder:
            path = export_onnx(RDNFeature.from_pretrained(weights), Path(folder) / "rdn.onnx", *args.sizes[0])
            session = onnxruntime.InferenceSession(str(path), providers=["CPUExecutionProvider"])
        reference = load_rdn(weights).eval()
        for height, width in args.sizes:
            image = torch.rand(1, 3, height, width)
            subpixel = torch.rand(1, 300, 2) * torch.tensor([width - 1.0, height - 1.0])
            for kind, points in (("grid", grid_points(height, width, stride=4)[None]), ("sub-pixel", subpixel)):
                with torch.no_grad():
                    expected = reference.at_points(image, points)
                outputs = session.run(None, {"image": image.numpy(), "keypoints": points.numpy()})
                error = (torch.from_numpy(outputs[0]) - expected).abs().max().item()
                scores = "-"
                if reference.matchability is not None:
                    with torch.no_grad():
                        expected_scores = reference.matchability_at(reference.encode(image), points)
                    scores = f"{(torch.from_numpy(outputs[1]) - expected_scores).abs().max().item():.1e}"
                print(f"| {weights} | {height}x{width} | {points.shape[1]} {kind} | {error:.1e} | {scores} |")


if __name__ == "__main__":
    main()
