"""ONNX export: onnxruntime's descriptors (and matchability scores) equal PyTorch's at grid and sub-pixel points, at
two image sizes, for models that pool every pixel and lattice models."""

import json

import pytest
import torch
from torch import nn

from rdn_kornia import RDNFeature
from rdn_kornia.geometry import grid_points
from rdn_kornia.models import RDN
from rdn_kornia.models.fen import TILE_SIZE
from rdn_kornia.onnx_export import export_onnx
from rdn_kornia.weights import load_rdn

from .markers import needs_int8

ort = pytest.importorskip("onnxruntime")
pytest.importorskip("onnxscript")

SIZES = [(64, 96), (45, 70)]  # the exported size, and another one through the dynamic axes


def _session(path):
    return ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])


@pytest.fixture(scope="module")
def random_rdn():
    torch.manual_seed(0)
    return RDN(mchan=1).eval()


@pytest.fixture(scope="module")
def shipped(tmp_path_factory):
    """The shipped weights: (PyTorch reference with its BatchNorm, so the folding is tested too, onnxruntime)."""
    path = export_onnx(RDNFeature.from_pretrained(), tmp_path_factory.mktemp("onnx") / "shipped.onnx", *SIZES[0])
    return load_rdn().eval(), _session(path)


def _points(height, width, kind):
    if kind == "grid":
        return grid_points(height, width, stride=4)[None]
    generator = torch.Generator().manual_seed(1)
    points = torch.rand(1, 300, 2, generator=generator) * torch.tensor([width + 6.0, height + 6.0]) - 3.0
    assert (points != points.round()).all()  # sub-pixel, some outside the image (border values)
    return points


def _assert_parity(rdn, session, size, kind):
    image = torch.rand(1, 3, *size)
    points = _points(*size, kind)
    with torch.no_grad():
        expected = rdn.at_points(image, points)
    outputs = session.run(None, {"image": image.numpy(), "keypoints": points.numpy()})
    assert len(outputs) == (1 if rdn.matchability is None else 2)
    descriptors = outputs[0]
    assert descriptors.shape == (1, points.shape[1], 256)
    assert (torch.from_numpy(descriptors) - expected).abs().max() < 1e-4
    if rdn.matchability is not None:
        with torch.no_grad():
            scores = rdn.matchability_at(rdn.encode(image), points)
        assert outputs[1].shape == (1, points.shape[1]) and scores.std() > 0.01  # scores that vary over the points
        assert (torch.from_numpy(outputs[1]) - scores).abs().max() < 1e-4


@pytest.mark.parametrize("size", SIZES)
@pytest.mark.parametrize("kind", ["grid", "subpixel"])
def test_onnxruntime_descriptors_equal_pytorch(shipped, size, kind):
    _assert_parity(*shipped, size, kind)


@needs_int8
def test_an_int8_feature_exports_its_float32_network(tmp_path):
    path = export_onnx(RDNFeature.from_pretrained(int8=True), tmp_path / "int8.onnx", *SIZES[0])
    _assert_parity(load_rdn().eval(), _session(path), SIZES[0], "grid")


@pytest.mark.slow
def test_random_weights_dynamic_and_static(tmp_path, random_rdn):
    path = tmp_path / "rdn.onnx"
    dynamic = _session(export_onnx(random_rdn, path, *SIZES[0]))
    assert any(isinstance(module, nn.BatchNorm2d) for module in random_rdn.modules())  # a folded copy was exported
    assert random_rdn.fen.tile_size == TILE_SIZE  # the export leaves the model's own setting
    for size in SIZES:
        for kind in ("grid", "subpixel"):
            _assert_parity(random_rdn, dynamic, size, kind)
    static = _session(export_onnx(random_rdn, path, *SIZES[1], dynamic=False, overwrite=True))
    assert sorted(tmp_path.iterdir()) == [path]  # replaced in place: no partial file, no external weights file
    assert static.get_inputs()[0].shape == [1, 3, *SIZES[1]]
    _assert_parity(random_rdn, static, SIZES[1], "subpixel")
    with pytest.raises(Exception, match="image"):  # onnxruntime's InvalidArgument names the input
        static.run(
            None, {"image": torch.rand(1, 3, *SIZES[0]).numpy(), "keypoints": _points(*SIZES[0], "grid").numpy()}
        )


@pytest.mark.parametrize("kind", ["grid", "subpixel"])
def test_lattice_model_exports_and_pools_its_grid_samples(tmp_path_factory, kind):
    """A lattice model's graph runs FEN densely and pools its stride-4 samples; 66 x 97 has cells without a sample
    (the last 2 rows and 1 column of 8-px cells), which repeat the cell before them as in PyTorch."""
    rdn = load_rdn("realphoto").eval()
    assert rdn.lattice
    path = export_onnx(rdn, tmp_path_factory.mktemp("onnx") / "lattice.onnx", *SIZES[0])
    session = _session(path)
    for size in (SIZES[0], (66, 97)):
        _assert_parity(rdn, session, size, kind)


def test_graph_axes_and_names(shipped):
    session = shipped[1]
    inputs = {node.name: node.shape for node in session.get_inputs()}
    assert inputs == {"image": [1, 3, "height", "width"], "keypoints": [1, "num_keypoints", 2]}
    assert [(node.name, node.shape) for node in session.get_outputs()] == [
        ("descriptors", [1, "num_keypoints", 256]),
        ("scores", [1, "num_keypoints"]),
    ]
    assert json.loads(session.get_modelmeta().custom_metadata_map["rdn_kornia.config"]) == load_rdn().config


def test_refuses_an_existing_file(tmp_path, random_rdn):
    path = tmp_path / "rdn.onnx"
    path.write_text("keep me")
    with pytest.raises(FileExistsError, match="rdn.onnx.*--overwrite"):
        export_onnx(random_rdn, path)
    assert path.read_text() == "keep me" and sorted(tmp_path.iterdir()) == [path]


def test_refuses_what_it_cannot_export(tmp_path, random_rdn):
    with pytest.raises(TypeError, match="RDNFeature, RDNDescriptor or RDN.*Conv2d"):
        export_onnx(nn.Conv2d(3, 3, 1), tmp_path / "conv.onnx")
    with pytest.raises(ValueError, match="height and width must be >= 2"):
        export_onnx(random_rdn, tmp_path / "tiny.onnx", height=1, width=8)
    with pytest.raises(ValueError, match="opset must be >= 18.*17"):
        export_onnx(random_rdn, tmp_path / "old.onnx", opset=17)
    assert not any(tmp_path.iterdir())
