"""hloc's naming rules and the crash-safe shard merge shared by extract and match-pairs."""

import h5py
import numpy as np
import pytest

from rdn_kornia.hloc import list_h5_names, names_to_pair
from rdn_kornia.hloc.h5 import (
    COMPLETE_ATTR,
    SETTINGS_ATTR,
    check_output,
    complete_names,
    merge_shards,
    shard_names,
    shard_path,
    write_group,
)

from .helpers import contents


def test_names_follow_hloc():
    assert names_to_pair("db/a.jpg", "query/day/b.jpg") == "db-a.jpg/query-day-b.jpg"


def test_list_h5_names_are_the_groups_holding_datasets(tmp_path):
    with h5py.File(tmp_path / "f.h5", "w") as file:
        file.create_dataset("a.jpg/keypoints", data=np.zeros((2, 2)))
        file.create_dataset("db/sub/b.jpg/keypoints", data=np.zeros((2, 2)))
        file.create_group("empty/c.jpg")
        assert list_h5_names(file) == ["a.jpg", "db/sub/b.jpg"]


def shard(path, settings, groups, cut_short=()):
    with h5py.File(path, "w") as file:
        file.attrs[SETTINGS_ATTR] = settings
        for name, value in groups.items():
            write_group(file, name, {"values": np.full(3, value)}, {"values": {"unit": "px"}})
        for name in cut_short:
            file.create_dataset(f"{name}/values", data=np.zeros(3))  # datasets, but no completion mark
        assert sorted(complete_names(file)) == sorted(groups)
    return path


def test_merge_keeps_the_output_adds_complete_groups_then_deletes_shards(tmp_path):
    output = tmp_path / "out.h5"
    shard(output, "s", {"a": 1})
    first = shard(shard_path(output, 0), "s", {"a": 2, "db/b": 3}, cut_short=["c"])
    second = shard(shard_path(output, 1), "s", {"db/b": 4, "d": 5})
    merge_shards(output, [first, second], "s")
    with h5py.File(output, "r") as file:
        assert list_h5_names(file) == ["a", "d", "db/b"]  # "c" was cut short: redone, not merged
        assert [file[name]["values"][0] for name in ("a", "db/b", "d")] == [1, 3, 5]  # the first copy wins
        assert file["d/values"].attrs["unit"] == "px" and COMPLETE_ATTR not in file["d"].attrs
        assert file.attrs[SETTINGS_ATTR] == "s"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out.h5"]


def test_a_merge_that_fails_leaves_output_and_shards_as_they_were(tmp_path, monkeypatch):
    output = shard(tmp_path / "out.h5", "s", {"a": 1})
    before = contents(output)
    pending = shard(shard_path(output, 0), "s", {"b": 2})

    def fail(*args, **kwargs):
        raise OSError("disk full")

    monkeypatch.setattr(h5py.Group, "copy", fail)
    with pytest.raises(OSError, match="disk full"):
        merge_shards(output, [pending], "s")
    assert contents(output) == before and pending.exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out.h5", "out.h5.rank0.h5"]  # no temporary file left


def test_check_output_refuses_files_of_other_programs_and_settings(tmp_path):
    assert check_output(tmp_path / "absent.h5", "s", "features") == []
    ours = shard(tmp_path / "ours.h5", "s", {})
    with h5py.File(ours, "a") as file:
        file.create_dataset("x.jpg/keypoints", data=np.zeros((1, 2)))
    assert check_output(ours, "s", "features") == ["x.jpg"]
    with pytest.raises(FileExistsError, match=r"ours.h5 holds features written with other settings \(s\)"):
        check_output(ours, "t", "features")
    for name, fill in (("empty.h5", lambda file: None), ("groups.h5", lambda file: file.create_group("g"))):
        with h5py.File(tmp_path / name, "w") as file:
            fill(file)
        before = (tmp_path / name).read_bytes()
        with pytest.raises(FileExistsError, match=f"{name} was not written by rdn-kornia"):
            check_output(tmp_path / name, "s", "features")
        assert (tmp_path / name).read_bytes() == before


def test_shard_names_refuse_other_settings_and_skip_what_a_kill_cut_short(tmp_path):
    other = shard(tmp_path / "other.h5", "t", {"a": 1})
    with pytest.raises(FileExistsError, match=r"other.h5 holds features of an interrupted run with other settings"):
        shard_names(other, "s", "features")
    with h5py.File(tmp_path / "bare.h5", "w"):  # killed before its settings were flushed
        pass
    (tmp_path / "torn.h5").write_bytes(other.read_bytes()[:1000])
    assert shard_names(tmp_path / "bare.h5", "s", "features") == shard_names(tmp_path / "torn.h5", "s", "x") == []
    assert shard_names(shard(tmp_path / "ours.h5", "s", {"a": 1}, cut_short=["b"]), "s", "features") == ["a"]
