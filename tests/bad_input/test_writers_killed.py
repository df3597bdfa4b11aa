"""Writers under SIGKILL: ``extract`` and ``match-pairs`` killed at any write must leave what a re-run completes into
exactly the file of a clean run.

Each run is a forked child that counts the writes it makes (h5py group, dataset and attribute writes, flushes,
closes and copies; the merge's file copy, ``os.replace`` and deletions) and SIGKILLs itself just before the k-th:
deterministic points instead of timings. The slow tests kill at every point, including inside the final merge.
"""

import os
import pathlib
import shutil
import signal
import traceback
from collections import Counter
from collections.abc import Callable
from pathlib import Path

import h5py
import pytest
import torch

from rdn_kornia.hloc import list_h5_names, match_pairs
from rdn_kornia.hloc.h5 import complete_names
from tests.hloc.helpers import contents, extract, image_folder, make_feature, save

#: the operations a killed writer is stopped before, by owner and attribute
WRITES = [
    (h5py.Group, "create_group"),
    (h5py.Group, "create_dataset"),
    (h5py.Group, "copy"),
    (h5py.AttributeManager, "__setitem__"),
    (h5py.AttributeManager, "__delitem__"),
    (h5py.File, "flush"),
    (h5py.File, "close"),
    (shutil, "copyfile"),
    (os, "replace"),
    (pathlib.Path, "unlink"),
]

KillPoint = int | tuple[str, int]  # the k-th write of all, or the k-th call of one operation such as "os.replace"


def _count_writes(kill_at: KillPoint | None) -> Counter:
    calls: Counter = Counter()
    for owner, attribute in WRITES:
        name = f"{owner.__name__}.{attribute}"

        def counted(*args, _original=getattr(owner, attribute), _name=name, **kwargs):
            calls["all"] += 1
            calls[_name] += 1
            if kill_at in (calls["all"], (_name, calls[_name])):
                os.kill(os.getpid(), signal.SIGKILL)
            return _original(*args, **kwargs)

        setattr(owner, attribute, counted)
    return calls


def run(target: Callable[[], object], kill_at: KillPoint | None = None) -> int | None:
    """Run ``target`` in a forked child, killed just before write ``kill_at``: the writes it made if it finished,
    ``None`` if it was killed."""
    read_end, write_end = os.pipe()
    pid = os.fork()
    if pid == 0:  # the child: one thread, so that every run computes bit-identical features
        code = 1
        try:
            os.close(read_end)
            torch.set_num_threads(1)
            calls = _count_writes(kill_at)
            target()
            os.write(write_end, str(calls["all"]).encode())
            code = 0
        except BaseException:
            traceback.print_exc()
        finally:
            os._exit(code)
    os.close(write_end)
    _, status = os.waitpid(pid, 0)
    with os.fdopen(read_end) as pipe:
        written = pipe.read()
    if os.WIFSIGNALED(status):
        assert os.WTERMSIG(status) == signal.SIGKILL
        return None
    assert os.WEXITSTATUS(status) == 0, f"the writer failed (exit {os.WEXITSTATUS(status)}), see its stderr"
    return int(written)


class Scenario:
    """A writer run that completes an existing output (the case that once lost it), its start and its clean end."""

    def __init__(self, root: Path, writer: str, photo: torch.Tensor) -> None:
        self.root, self.writer = root, writer
        images = image_folder(root / "images", photo)
        save(photo, images / "c.png", 10, 10, 80, 72)
        first = root / "first"
        save(photo, first / "a.png", 200, 180, 128, 96)  # the image a.png of `images`
        self.features = root / "features.h5"
        run(lambda: extract(images, self.features, make_feature()))
        if writer == "extract":
            self.output, self.start = "features.h5", root / "start.h5"
            run(lambda: extract(first, self.start, make_feature()))
            self.target = lambda folder: extract(images, folder / self.output, make_feature())
        else:
            self.output, self.start = "matches.h5", root / "start.h5"
            (root / "first.txt").write_text("a.png sub/b.ppm\n")
            (root / "pairs.txt").write_text("a.png sub/b.ppm\nc.png a.png\nsub/b.ppm c.png\n")
            run(lambda: match_pairs(self.features, root / "first.txt", self.start, progress=False))
            self.target = lambda folder: match_pairs(
                self.features, root / "pairs.txt", folder / self.output, progress=False
            )
        self.clean = self.folder("clean")
        self.writes = run(lambda: self.target(self.clean))

    def folder(self, name: str) -> Path:
        """A folder holding the start output."""
        folder = self.root / name
        folder.mkdir()
        shutil.copyfile(self.start, folder / self.output)
        return folder

    def killed(self, kill_at: KillPoint, name: str) -> Path:
        """A folder where a run completing the start output was killed at ``kill_at``."""
        folder = self.folder(name)
        assert run(lambda: self.target(folder), kill_at) is None, f"the writer finished before write {kill_at}"
        return folder

    def saved(self, folder: Path) -> set[str]:
        """The results on disk: in the output (which must stay readable) or complete in a readable shard."""
        with h5py.File(folder / self.output, "r") as file:
            names = set(list_h5_names(file))
        for shard in folder.glob("*.rank*.h5"):
            try:
                with h5py.File(shard, "r") as file:
                    names.update(complete_names(file))
            except OSError:
                pass
        return names

    def check(self, folder: Path) -> None:
        assert contents(folder / self.output) == contents(self.clean / self.output)
        assert sorted(path.name for path in folder.iterdir()) == [self.output]  # no shard or temporary file left


@pytest.fixture(scope="module", params=["extract", "match-pairs"])
def scenario(request, tmp_path_factory, photo) -> Scenario:
    return Scenario(tmp_path_factory.mktemp(request.param), request.param, photo)


@pytest.mark.parametrize("kill_at", [("os.replace", 1), ("Path.unlink", 1)], ids=["before_replace", "after_replace"])
def test_killed_around_the_final_replace(scenario, kill_at):
    before = contents(scenario.start)
    folder = scenario.killed(kill_at, f"killed-{kill_at[0]}")
    after = contents(folder / scenario.output)
    assert after == before if kill_at[0] == "os.replace" else after == contents(scenario.clean / scenario.output)
    assert any(path.name.endswith(".rank0.h5") for path in folder.iterdir())  # results not yet merged stay
    run(lambda: scenario.target(folder))
    scenario.check(folder)


def test_killed_mid_run_keeps_what_was_flushed(scenario):
    folder = scenario.killed(("File.flush", 4), "mid-run")  # just after the first new result
    with h5py.File(next(folder.glob("*.rank0.h5")), "r") as shard:
        assert len(complete_names(shard)) == 1
    run(lambda: scenario.target(folder))
    scenario.check(folder)


@pytest.mark.slow
def test_killed_at_every_write_loses_nothing_saved_and_rerun_ends_like_a_clean_run(scenario):
    assert scenario.writes > 20
    saved = scenario.saved(scenario.folder("start"))
    for kill_at in range(1, scenario.writes + 1):
        folder = scenario.killed(kill_at, f"killed-{kill_at}")
        now = scenario.saved(folder)
        assert saved <= now, f"killed before write {kill_at}: lost {sorted(saved - now)}"
        saved = now
        run(lambda: scenario.target(folder))
        scenario.check(folder)


@pytest.mark.slow
def test_killed_twice_then_rerun_ends_like_a_clean_run(scenario):
    for kill_at in range(1, scenario.writes + 1, 3):
        folder = scenario.killed(kill_at, f"twice-{kill_at}")
        run(lambda: scenario.target(folder), kill_at)  # the re-run killed too, or finished: fewer writes are left
        run(lambda: scenario.target(folder))
        scenario.check(folder)
