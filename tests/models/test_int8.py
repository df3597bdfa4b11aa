import copy
import io
import json
import platform

import pytest
import torch
import torch.nn.functional as F

from rdn_kornia import RDNFeature
from rdn_kornia.cpu import Int8Unsupported, int8_supported
from rdn_kornia.feature import RDNDescriptor
from rdn_kornia.models import RDN, optimize_for_inference
from rdn_kornia.models.int8 import calibrate_int8
from rdn_kornia.weights import INT8_CALIBRATION, PRETRAINED, int8_calibration

from ..markers import needs_int8
from .test_fusion import trained_like


def cosines(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    return F.cosine_similarity(a.flatten(0, -2), b.flatten(0, -2), dim=-1)


@needs_int8
def test_shipped_default_in_int8_describes_a_photo_as_float32_does(photo):
    image = photo[..., :240, :320]
    with torch.inference_mode():
        _, _, float32 = RDNFeature.from_pretrained(bf16=False)(image)
        _, _, int8 = RDNFeature.from_pretrained(int8=True)(image)
    agreement = cosines(float32, int8)
    # rounding only: a wrong scale, zero point or layer order drops the mean below 0.95 (0.92 with a shifted input)
    assert agreement.mean() > 0.995
    assert agreement.quantile(0.01) > 0.98
    assert not torch.equal(float32, int8)  # int8 did run


def test_calibration_ships_for_every_shipped_model_and_matches_its_weights():
    for name in PRETRAINED:
        descriptor = RDNDescriptor(name)
        ranges = int8_calibration(descriptor.weights_sha256)  # by digest: retrained weights need a new calibration
        assert ranges is not None, f"{name}: run scripts/calibrate_int8.py"
        entries = json.loads(INT8_CALIBRATION.read_text())["weights"]
        assert entries[descriptor.weights_sha256]["name"] == name
        assert len(ranges) == 8  # FEN's 9 convolutions but the last
        assert all(low <= 0 < high for low, high in ranges)
        assert all(low == 0 for low, _ in ranges[:6])  # ReLU outputs


def test_int8_is_refused_where_it_cannot_run():
    for options in ({"bf16": True}, {"compile": True}, {"optimize": False}):
        with pytest.raises(ValueError, match="int8=True runs the optimised"):
            RDNFeature.from_pretrained(int8=True, **options)
    untrained = RDNFeature(mchan=1, lattice=True, optimize=True).descriptor
    with pytest.raises(ValueError, match="no int8 calibration ships for an untrained network.*calibrate_int8"):
        RDNDescriptor(None, mchan=1, lattice=True, optimize=True, int8=True)
    with pytest.raises(ValueError, match="BatchNorm folded"):
        RDN(mchan=1, lattice=True).eval().fen.quantize([(0.0, 1.0)] * 8)
    with pytest.raises(ValueError, match="one activation range per convolution"):
        untrained.rdn.fen.quantize([(0.0, 1.0)] * 7)


def test_int8_is_refused_without_onednn_int8(monkeypatch):
    monkeypatch.setattr(platform, "machine", lambda: "aarch64")
    assert not int8_supported()
    with pytest.raises(Int8Unsupported, match="'aarch64'.*int8=False"):
        RDNFeature.from_pretrained(int8=True)


@needs_int8
def test_own_weights_calibrated_and_quantized(photo):
    rdn = optimize_for_inference(trained_like(RDN(mchan=1, lattice=True)))
    image = photo[..., :96, :128]
    with torch.no_grad():
        float32 = rdn.fen.lattice(image)
        layers = list(rdn.fen.lattice_layers(image))
        ranges = calibrate_int8(rdn.fen, [photo[..., 128:, 128:]])
        exact = calibrate_int8(rdn.fen, [image], quantile=1.0)
        rdn.fen.quantize(ranges)
        int8 = rdn.fen.lattice(image)
        copied = copy.deepcopy(rdn).fen.lattice(image)  # packs its own weights again
        buffer = io.BytesIO()
        torch.save(rdn, buffer)
        buffer.seek(0)
        pickled = torch.load(buffer, weights_only=False).fen.lattice(image)
        with torch.enable_grad():
            trained = rdn.fen.lattice(image)  # gradients need the float network
        rdn.fen.train()
        in_training_mode = rdn.fen.lattice(image)
        rdn.fen.eval()
        assert not rdn.fen._runs_int8(image.to("meta"))  # another device than the CPU runs float32
        rdn.fen.quantize(None)
        back = rdn.fen.lattice(image)
    assert torch.equal(F.normalize(layers[-1], dim=1), float32)
    assert exact == tuple((float(layer.min()), float(layer.max())) for layer in layers[:-1])
    assert cosines(float32.movedim(1, -1), int8.movedim(1, -1)).mean() > 0.99
    assert not torch.equal(float32, int8)
    assert torch.equal(copied, int8) and torch.equal(pickled, int8)
    assert torch.equal(trained, float32)
    assert torch.equal(in_training_mode, float32)  # training mode: float (the folded net has no BatchNorm left)
    assert torch.equal(back, float32)


@needs_int8
def test_int8_tiles_equal_the_whole_image(photo):
    feature = RDNFeature.from_pretrained(int8=True)
    fen = feature.descriptor.rdn.fen
    image = photo[..., :200, :280]
    with torch.inference_mode():
        whole = fen.lattice(image)
        fen.tile_size = 96
        tiled = fen.lattice(image)
    # the same integers in every tile; the float first layer may round a value the other way at a tile's edge
    assert (whole - tiled).abs().max() < 0.05
    assert cosines(whole.movedim(1, -1), tiled.movedim(1, -1)).min() > 0.999


@needs_int8
@pytest.mark.parametrize(("batch", "rows"), [(1, 7), (1, 1), (2, 3)])
def test_the_first_layer_in_strips_equals_the_whole_image(photo, monkeypatch, batch, rows):
    from rdn_kornia.models import int8

    fen = RDNFeature.from_pretrained(int8=True).descriptor.rdn.fen
    first = fen._int8_layers[4][0]
    image = fen._standardize(photo[..., :200, :280].expand(batch, -1, -1, -1))
    image = image.contiguous(memory_format=torch.channels_last)
    with torch.inference_mode():
        whole = int8.first_layer(first, image)
        monkeypatch.setattr(int8, "MMAP_THRESHOLD_MAX", 0)  # strips at any size
        monkeypatch.setattr(int8, "_STRIP_BYTES", rows * batch * first.weight.shape[0] * 280 * 4)
        strips = int8.first_layer(first, image)
    assert strips.shape == whole.shape and strips.dtype == torch.uint8
    assert strips.is_contiguous(memory_format=torch.channels_last)
    # the same sum at every pixel, to a rounding step (a strip off by a row or without its padding changes most)
    assert (strips.int() - whole.int()).abs().max() <= 1
    assert strips.ne(whole).float().mean() < 1e-4
    assert whole.float().mean() > 1  # not all zero


def test_int8_refuses_a_first_layer_that_changes_the_image_size():
    rdn = optimize_for_inference(trained_like(RDN(mchan=1, lattice=True)))
    rdn.fen.ops[0].padding = (0, 0)
    with pytest.raises(ValueError, match="first convolution to keep the image's size"):
        rdn.fen.quantize(((0.0, 1.0),) * 8)


def test_calibration_needs_images_and_eval_mode():
    fen = RDN(mchan=1, lattice=True).fen
    with pytest.raises(ValueError, match="eval mode"):
        calibrate_int8(fen, [torch.rand(1, 3, 32, 32)])
    with pytest.raises(ValueError, match="at least one image"):
        calibrate_int8(fen.eval(), [])
    with pytest.raises(ValueError, match="quantile"):
        calibrate_int8(fen, [torch.rand(1, 3, 32, 32)], quantile=0.2)


@needs_int8
def test_settings_tell_int8_apart():
    assert RDNFeature.from_pretrained(int8=True).settings["int8"] is True
    assert RDNFeature.from_pretrained(bf16=False).settings["int8"] is False


@needs_int8
def test_int8_is_the_default_only_where_bf16_is_not_native(monkeypatch):
    monkeypatch.setattr("rdn_kornia.feature.native_bf16", lambda: False)
    assert RDNFeature.from_pretrained().descriptor.int8
    assert not RDNFeature.from_pretrained().descriptor.bf16
    assert not RDNFeature.from_pretrained(bf16=False).descriptor.int8  # float32 asked for
    assert not RDNFeature.from_pretrained(compile=False, optimize=False).descriptor.int8
    assert not RDNFeature(mchan=1, lattice=True, optimize=True, bf16=None, int8=None).descriptor.int8  # no calibration
    monkeypatch.setattr("rdn_kornia.feature.native_bf16", lambda: True)
    assert not RDNFeature.from_pretrained().descriptor.int8


def test_no_int8_by_default_without_onednn_int8(monkeypatch):
    monkeypatch.setattr(platform, "machine", lambda: "aarch64")
    monkeypatch.setattr("rdn_kornia.feature.native_bf16", lambda: False)
    descriptor = RDNFeature.from_pretrained().descriptor
    assert not descriptor.int8 and not descriptor.bf16


@needs_int8
def test_int8_at_every_pixel_equals_int8_on_the_lattice_at_its_points(photo):
    fen = RDNFeature.from_pretrained("realphoto_m1", int8=True).descriptor.rdn.fen
    image = photo[..., 200:296, 180:308]
    with torch.inference_mode():
        dense = fen(image)
        lattice = fen.lattice(image)
        window = fen.region(image, 10, 50, 20, 70)
    # the same integers on both nets (the a trous equivalence); a mismatched stride, padding or dilation is far off
    assert cosines(dense[..., 2::4, 2::4].movedim(1, -1), lattice.movedim(1, -1)).min() > 0.9999
    assert torch.allclose(window, dense[..., 10:50, 20:70], atol=1e-5)
    float32 = RDNFeature.from_pretrained("realphoto_m1", bf16=False).descriptor.rdn.fen
    with torch.inference_mode():
        assert cosines(float32(image).movedim(1, -1), dense.movedim(1, -1)).mean() > 0.99
