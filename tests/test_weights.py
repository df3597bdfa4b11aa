import pytest
import torch

from rdn_kornia import RDN, RDNDescriptor, RDNFeature, load_rdn, save_rdn
from rdn_kornia.evaluation.protocol import reference_pair_accuracy
from rdn_kornia.training import RDNTraining
from rdn_kornia.weights import DEFAULT_WEIGHTS, PRETRAINED, export_checkpoint, weights_record


def test_save_and_load_round_trip(tmp_path):
    rdn = RDN(mchan=2, pool_sizes=(32, 8), fusion_dim=48).eval()
    path = save_rdn(rdn, tmp_path / "w.pt", {"note": "test"})
    loaded = load_rdn(path).eval()
    assert loaded.config == {"mchan": 2, "pool_sizes": [32, 8], "lattice": False, "fusion_dim": 48}
    image = torch.rand(1, 3, 40, 40)
    assert torch.allclose(loaded(image), rdn(image))
    assert weights_record(path) == {"note": "test"}
    with pytest.raises(FileExistsError, match="w.pt exists"):
        save_rdn(rdn, path)


def test_a_file_with_an_offset_head_is_refused_by_name(tmp_path):
    rdn = RDN(mchan=1, pool_sizes=(8,))
    torch.save({"config": {**rdn.config, "offset_head": True}, "state_dict": rdn.state_dict()}, tmp_path / "h.pt")
    with pytest.raises(ValueError, match="h.pt holds a learned offset head"):
        load_rdn(tmp_path / "h.pt")
    assert "offset_head" not in load_rdn(DEFAULT_WEIGHTS).config  # the shipped files' "offset_head: false" is read


def test_lightning_checkpoint_exports_small_weights(tmp_path):
    module = RDNTraining(mchan=1)
    checkpoint = {"state_dict": module.state_dict(), "hyper_parameters": dict(module.hparams), "global_step": 7}
    checkpoint["callbacks"] = {"Timer": {"time_elapsed": {"train": 12.34}}}
    torch.save(checkpoint, tmp_path / "last.ckpt")
    path = export_checkpoint(tmp_path / "last.ckpt", tmp_path / "rdn.pt", {"commit": "abc"})
    assert weights_record(path) == {"steps": 7, "epochs": 0, "commit": "abc", "train_seconds": 12.3}
    assert torch.equal(load_rdn(path).fen.ops[0].weight, module.rdn.fen.ops[0].weight)


def test_bad_weight_files_are_named(tmp_path):
    with pytest.raises(FileNotFoundError, match="absent.pt"):
        load_rdn(tmp_path / "absent.pt")
    torch.save({"config": {"mchan": 1}, "state_dict": {"fen.ops.0.weight": torch.zeros(1)}}, tmp_path / "other.pt")
    with pytest.raises(ValueError, match="other.pt does not fit"):
        load_rdn(tmp_path / "other.pt")


def test_shipped_weights_are_small_and_documented():
    assert PRETRAINED["builtin"].is_file() and PRETRAINED["builtin"].stat().st_size < 5e6
    record = weights_record()
    assert {"config", "commit", "steps", "train_seconds", "benchmark", "reference_pair"} <= set(record)
    assert "rdn_kornia.data.HomographyDataModule" in record["config"]


def test_the_narrower_option_ships_beside_the_default_with_its_record():
    record = weights_record("realphoto_m1")
    assert {"config", "recipe", "commit", "steps", "benchmark", "reference_pair"} <= set(record)
    assert "conf/rdn_realphoto_m1.yaml" in record["recipe"] and PRETRAINED["realphoto_m1"].stat().st_size < 5e6
    feature = RDNFeature.from_pretrained("realphoto_m1")
    assert feature.descriptor.config["mchan"] == 1 and feature.descriptor.config["lattice"]


@pytest.mark.parametrize("name", sorted(set(PRETRAINED) - {"builtin"}))  # the default among them
def test_shipped_weights_reproduce_their_recorded_accuracy(name):
    feature = RDNFeature.from_pretrained(name)
    reference = weights_record(name)["reference_pair"]
    accuracy = reference_pair_accuracy(feature, reference["photo"], reference["seeds"], reference["crop_size"])
    assert accuracy == pytest.approx(reference["mma@3"], abs=0.02)
    # and they are far from an untrained network of the same width
    untrained = RDNFeature(mchan=feature.descriptor.config["mchan"]).eval()
    assert accuracy > reference_pair_accuracy(untrained, reference["photo"], reference["seeds"]) + 0.1


def test_pretrained_descriptor_equals_optimized_from_pretrained():
    image = torch.rand(1, 3, 48, 64)
    lafs, _ = RDNFeature().detector(image)
    with torch.no_grad():
        plain = RDNDescriptor(DEFAULT_WEIGHTS).eval()(image, lafs)
        optimized = RDNFeature.from_pretrained(bf16=False).descriptor(image, lafs)
    assert torch.allclose(plain, optimized, atol=1e-5)


def test_from_pretrained_takes_bf16_where_the_cpu_has_it_and_records_the_choice(monkeypatch):
    import rdn_kornia.feature

    for native in (True, False):
        monkeypatch.setattr(rdn_kornia.feature, "native_bf16", lambda native=native: native)
        feature = RDNFeature.from_pretrained()
        assert feature.descriptor.bf16 is native and feature.settings["bf16"] is native
        assert RDNFeature.from_pretrained(bf16=not native).descriptor.bf16 is (not native)
    assert RDNDescriptor().bf16 is False  # the constructors stay float32 unless asked


def test_weights_name_the_shipped_file_or_a_path(tmp_path):
    assert RDNDescriptor("builtin").config == RDNDescriptor(PRETRAINED["builtin"]).config
    assert RDNDescriptor("builtin").weights_sha256 == RDNDescriptor(PRETRAINED["builtin"]).weights_sha256
    with pytest.raises(ValueError, match="mchan=3 was asked for"):
        RDNDescriptor("builtin", mchan=3)
    with pytest.raises(FileNotFoundError, match="shipped name"):
        RDNDescriptor("bulitin")


def test_weights_digest_ignores_folding_and_follows_the_weights():
    plain, optimized = RDNFeature(DEFAULT_WEIGHTS), RDNFeature.from_pretrained(bf16=False)
    assert plain.settings == optimized.settings
    assert RDNFeature(mchan=1).settings["weights_sha256"] != plain.settings["weights_sha256"]


def test_the_wide_fen_real_photo_weights_ship_with_their_recipe():
    feature = RDNFeature.from_pretrained("realphoto")
    record = weights_record("realphoto")
    assert feature.descriptor.config["lattice"] and feature.descriptor.config["mchan"] == 2 and record["steps"] > 0
    assert "conf/rdn_realphoto.yaml" in record["recipe"] and "mchan: 2" in record["config"]
    assert PRETRAINED["realphoto"].stat().st_size < 5e6
