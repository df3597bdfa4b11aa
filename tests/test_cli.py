"""``rdn-kornia demo`` and ``match`` (the LightningCLI subcommands are tested in tests/test_training_cli.py)."""

from rdn_kornia.cli import main


def test_demo_writes_a_picture_and_never_overwrites(tmp_path, capsys):
    output = tmp_path / "matches.png"
    assert main(["demo", "--crop-size", "96", "--output", str(output)]) == 0
    assert output.stat().st_size > 1000 and "matches" in capsys.readouterr().out
    before = output.read_bytes()
    assert main(["demo", "--crop-size", "96", "--output", str(output)]) == 2
    assert "exists; pass --overwrite" in capsys.readouterr().err and output.read_bytes() == before


def test_match_two_files(tmp_path, photo, capsys):
    from PIL import Image

    for name, crop in (("a.png", photo[0, :, 100:260, 100:300]), ("b.png", photo[0, :, 108:268, 116:316])):
        Image.fromarray((crop.permute(1, 2, 0).numpy() * 255).astype("uint8")).save(tmp_path / name)
    output = tmp_path / "m.png"
    assert main(["match", str(tmp_path / "a.png"), str(tmp_path / "b.png"), "--output", str(output)]) == 0
    assert output.is_file()
    for value in ("none", "0.5"):  # the neighbours' check's bound, or no check
        checked = tmp_path / f"m_{value}.png"
        command = ["match", str(tmp_path / "a.png"), str(tmp_path / "b.png"), "--output", str(checked)]
        assert main([*command, "--max-residual", value]) == 0 and checked.is_file()
    capsys.readouterr()
    command = ["match", str(tmp_path / "a.png"), str(tmp_path / "b.png"), "--output", str(tmp_path / "zero.png")]
    assert main([*command, "--max-residual", "0"]) == 2 and "max_residual" in capsys.readouterr().err
    missing = tmp_path / "missing.png"
    assert main(["match", str(missing), str(tmp_path / "b.png"), "--output", str(tmp_path / "x.png")]) == 2
    assert str(missing) in capsys.readouterr().err
