import os
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
import torch

import rdn_kornia.cpu
import rdn_kornia.feature
from rdn_kornia import RDNFeature
from rdn_kornia.cli import main
from rdn_kornia.cpu import (
    Bf16Unsupported,
    CompileUnsupported,
    bf16_kernels,
    compile_supported,
    cpu_report,
    int8_supported,
    load_adapted_threads,
    onednn_isa,
    other_runnable_threads,
    threads_for_load,
)
from rdn_kornia.matcher import RDNMatcher
from rdn_kornia.models import RDN, optimize_for_inference


@pytest.fixture
def image():
    return torch.rand(1, 3, 40, 56)


def _without_bf16(monkeypatch) -> None:
    """This process as on a CPU without any bfloat16: torch's probes read the hardware, so fake their answers."""
    monkeypatch.setattr(rdn_kornia.feature, "native_bf16", lambda: False)
    monkeypatch.setattr(rdn_kornia.cpu, "bf16_kernels", lambda: False)


def test_without_native_bf16_the_default_is_int8_where_onednn_has_it_else_float32(monkeypatch, image):
    _without_bf16(monkeypatch)
    feature = RDNFeature.from_pretrained()
    assert feature.descriptor.bf16 is False and feature.settings["bf16"] is False
    assert feature.descriptor.int8 is int8_supported() and feature.settings["int8"] is int8_supported()
    with torch.no_grad():
        descriptors = feature(image)[2]
        same = RDNFeature.from_pretrained(bf16=False, int8=int8_supported())(image)[2]
    assert descriptors.dtype == torch.float32 and torch.equal(descriptors, same)


def test_bf16_true_without_bf16_kernels_is_refused_at_the_first_call_by_name(monkeypatch, image):
    _without_bf16(monkeypatch)
    for feature in (RDNFeature.from_pretrained(bf16=True), RDNFeature(mchan=1, bf16=True).eval()):
        with pytest.raises(Bf16Unsupported, match=r"bf16=True .*bfloat16 convolutions.*bf16=False \(--no-bf16\)"):
            feature(image)
        with pytest.raises(Bf16Unsupported):
            feature.descriptor.encode(image)


def test_the_command_line_refuses_bf16_in_one_line(monkeypatch, tmp_path, capsys):
    _without_bf16(monkeypatch)
    output = tmp_path / "demo.png"
    assert main(["demo", "--bf16", "--output", str(output)]) == 2
    error = capsys.readouterr().err.strip().splitlines()
    assert error[-1].startswith("error: bf16=True (--bf16) needs a CPU") and "--no-bf16" in error[-1]
    assert not output.exists()


@pytest.mark.skipif(bf16_kernels(), reason="this CPU has bfloat16 convolutions: the refusal is faked above")
def test_on_this_cpu_without_bf16_kernels_bf16_true_is_refused_for_real(image):
    with pytest.raises(Bf16Unsupported, match=torch.backends.cpu.get_cpu_capability()):
        RDNFeature.from_pretrained(bf16=True)(image)


def test_compile_is_refused_where_aten_is_restricted_below_the_cpu_s_avx512(monkeypatch):
    monkeypatch.setattr(rdn_kornia.cpu, "_hardware_isa", lambda: "AVX-512")
    monkeypatch.setattr(torch.backends.cpu, "get_cpu_capability", lambda: "AVX2")
    monkeypatch.setenv("ATEN_CPU_CAPABILITY", "avx2")
    with pytest.raises(CompileUnsupported, match=r"ATEN_CPU_CAPABILITY=avx2 .*compile=False"):
        optimize_for_inference(RDN(mchan=1), compile=True)
    optimize_for_inference(RDN(mchan=1))  # eager runs
    monkeypatch.setattr(torch.backends.cpu, "get_cpu_capability", lambda: "AVX512")
    assert compile_supported()
    monkeypatch.setattr(rdn_kornia.cpu, "_hardware_isa", lambda: "AVX2")
    monkeypatch.setattr(torch.backends.cpu, "get_cpu_capability", lambda: "AVX2")
    assert compile_supported()  # an AVX2 CPU compiles at its own capability


@pytest.mark.skipif(compile_supported(), reason="inductor compiles here: the refusal is faked above")
def test_under_a_real_restriction_compile_is_refused():
    with pytest.raises(CompileUnsupported):
        RDNFeature.from_pretrained(compile=True)


def test_the_cpu_report_names_the_kernels_in_use():
    report = cpu_report()
    assert report["aten"] == torch.backends.cpu.get_cpu_capability()
    assert f"ATen {report['aten']}" in report["label"] and f"oneDNN {report['onednn']}" in report["label"]
    if torch.backends.mkldnn.is_available() and torch.backends.cpu.get_cpu_capability() != "DEFAULT":
        assert report["onednn"] != "unknown"


@pytest.mark.skipif(not os.environ.get("ONEDNN_MAX_CPU_ISA"), reason="only under ONEDNN_MAX_CPU_ISA (.ci/run)")
def test_a_restricted_instruction_set_takes_effect():
    """``.ci/run``'s second pass restricts torch to AVX2: ATen and oneDNN must both obey."""
    asked = os.environ["ONEDNN_MAX_CPU_ISA"].upper()
    isa = onednn_isa().upper().replace(" ", "").replace("-", "").replace(".", "")
    assert asked.replace("_", "").replace(".", "") in isa, (asked, onednn_isa())
    assert "AVX512" not in isa and "AMX" not in isa
    if os.environ.get("ATEN_CPU_CAPABILITY"):
        assert torch.backends.cpu.get_cpu_capability() == os.environ["ATEN_CPU_CAPABILITY"].upper()
    assert cpu_report()["restricted"]["ONEDNN_MAX_CPU_ISA"] == os.environ["ONEDNN_MAX_CPU_ISA"]


@pytest.mark.parametrize(("cap", "allows"), [("AVX2", False), ("SSE41", False), ("AVX512_CORE_AMX", True), ("", True)])
def test_a_onednn_restriction_below_avx512_rules_bf16_out(monkeypatch, cap, allows):
    """torch's probes read the hardware: under ``ONEDNN_MAX_CPU_ISA=AVX2`` an AMX CPU must choose as an AVX2 one."""
    monkeypatch.setenv("ONEDNN_MAX_CPU_ISA", cap)
    assert rdn_kornia.cpu._restriction_allows_bf16() is allows


def _proc(root, running: int, states: list[str]):
    """A fake ``/proc``: ``procs_running`` and this process's threads in ``states`` (names with spaces and parens)."""
    (root / "self" / "task").mkdir(parents=True)
    (root / "stat").write_text(f"cpu  1 2 3 4\nctxt 99\nprocs_running {running}\nprocs_blocked 0\n")
    for number, state in enumerate(states):
        (root / "self" / "task" / str(number)).mkdir()
        (root / "self" / "task" / str(number) / "stat").write_text(f"{number} (py (worker) {number}) {state} 1 1 1 0")
    return root


def test_other_runnable_threads_counts_the_runnable_threads_of_other_processes(tmp_path):
    assert other_runnable_threads(_proc(tmp_path / "a", 5, ["R", "S", "R"])) == 3
    assert other_runnable_threads(_proc(tmp_path / "b", 1, ["R", "R"])) == 0  # never below 0
    undecodable = _proc(tmp_path / "c", 4, ["R"])
    (undecodable / "self" / "task" / "1").mkdir()
    (undecodable / "self" / "task" / "1" / "stat").write_bytes(b"1 (\xff\xfe) R 1 1")  # a name that is not UTF-8
    assert other_runnable_threads(undecodable) == 2
    assert other_runnable_threads(tmp_path / "missing") is None


def test_threads_for_load_leaves_the_cores_others_keep_busy(tmp_path, monkeypatch):
    monkeypatch.setattr(os, "cpu_count", lambda: 4)
    assert threads_for_load(4, _proc(tmp_path / "idle", 1, ["R"])) == 4
    assert threads_for_load(2, _proc(tmp_path / "one", 2, ["R"])) == 2
    assert threads_for_load(4, _proc(tmp_path / "two", 3, ["R"])) == 2
    assert threads_for_load(4, _proc(tmp_path / "all", 9, ["R"])) == 1  # at least one
    assert threads_for_load(3, tmp_path / "missing") == 3


@pytest.mark.skipif(not Path("/proc/stat").is_file(), reason="reads Linux's /proc")
def test_two_busy_loops_are_counted_and_leave_their_cores():
    loops = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(2)]
    try:
        deadline, counted = time.monotonic() + 10, 0
        while counted < 2 and time.monotonic() < deadline:  # until both spin (on a core, or waiting for one)
            time.sleep(0.2)
            counted = other_runnable_threads()
        assert counted >= 2
        cores = os.cpu_count()
        assert threads_for_load(cores) <= max(1, cores - 2)
    finally:
        for loop in loops:
            loop.kill()
            loop.wait()


@pytest.fixture
def adapting(monkeypatch):
    """Two torch threads, and every adaptation lowering them to one (as beside busy loops): its calls, counted."""
    monkeypatch.delenv("RDN_KORNIA_ADAPTIVE_THREADS")  # as a user's process has it: adapting
    threads = torch.get_num_threads()
    torch.set_num_threads(2)
    calls = []
    monkeypatch.setattr(rdn_kornia.cpu, "threads_for_load", lambda threads: calls.append(threads) or 1)
    yield calls
    torch.set_num_threads(threads)


def test_load_adapted_threads_lowers_torchs_threads_for_the_block_only(adapting, monkeypatch):
    with load_adapted_threads() as used:
        assert used == 1 and torch.get_num_threads() == 1
        with load_adapted_threads() as inner:  # a block inside a block keeps the count, without reading the load
            assert inner == 1 and torch.get_num_threads() == 1
        assert torch.get_num_threads() == 1
    assert torch.get_num_threads() == 2 and len(adapting) == 1
    with pytest.raises(RuntimeError, match="inside"), load_adapted_threads():
        raise RuntimeError("inside")
    assert torch.get_num_threads() == 2
    monkeypatch.setenv("RDN_KORNIA_ADAPTIVE_THREADS", "0")
    with load_adapted_threads() as used:
        assert used == 2 and torch.get_num_threads() == 2


def test_each_python_thread_adapts_its_own_count(adapting):
    entered, leave, seen = threading.Event(), threading.Event(), []

    def other() -> None:
        torch.set_num_threads(2)
        with load_adapted_threads() as used:
            seen.append(used)
            entered.set()
            leave.wait(10)
        seen.append(torch.get_num_threads())

    thread = threading.Thread(target=other)
    thread.start()
    assert entered.wait(10)
    assert torch.get_num_threads() == 2  # the other thread's lowered count is its own
    with load_adapted_threads() as used:
        seen.append(used)
    leave.set()
    thread.join(10)
    assert seen == [1, 1, 2] and torch.get_num_threads() == 2


@pytest.mark.parametrize("weights", [None, "realphoto_wide_m2"], ids=["no head", "matchability head"])
def test_every_public_call_adapts_once(adapting, monkeypatch, image, weights):
    """Each public call of the feature, its descriptor and the matcher reads the load once (the calls inside it keep
    that count) and runs with the adapted count."""
    seen = []
    encode = RDN.encode

    def recording(self, *args, **kwargs):
        seen.append(torch.get_num_threads())
        return encode(self, *args, **kwargs)

    monkeypatch.setattr(RDN, "encode", recording)
    feature = RDNFeature(mchan=1).eval() if weights is None else RDNFeature.from_pretrained(weights)
    descriptor, matcher = feature.descriptor, RDNMatcher(feature)
    with torch.no_grad():
        grid0, grid1 = matcher.describe(image), matcher.describe(image)
        points = grid0.points.reshape(1, -1, 2)
        calls = [
            lambda: feature(image),
            lambda: descriptor(image, feature(image)[0]),
            lambda: descriptor.encode(image),
            lambda: descriptor.describe(grid0.maps, points),
            lambda: descriptor.dense(image),
            lambda: matcher({"image0": image, "image1": image}),
            lambda: matcher.match_pair(image, image),
            lambda: matcher.match_described(grid0, grid1),
            lambda: matcher.match_grids(grid0.descriptors, grid0.points, grid1.descriptors, grid1.points),
        ]
        if descriptor.has_matchability:
            calls.append(lambda: descriptor.matchability(grid0.maps, points))
        adapting.clear()
        for number, call in enumerate(calls, 1):
            call()
            # the descriptor's call above makes two: the feature's, then the descriptor's own
            assert len(adapting) == number + (number > 1), f"call {number}"
    assert set(seen) == {1} and torch.get_num_threads() == 2
