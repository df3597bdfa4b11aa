import numpy as np
import pytest
import torch
from skimage import data


@pytest.fixture(autouse=True)
def _seed() -> None:
    torch.manual_seed(0)


@pytest.fixture(autouse=True)
def _fixed_threads(monkeypatch) -> None:
    """torch's thread count as set, whatever the machine's load (rdn_kornia.cpu.load_adapted_threads): tests that
    compare two calls bit for bit must not see them run with different counts (tests/test_cpu.py unsets it)."""
    monkeypatch.setenv("RDN_KORNIA_ADAPTIVE_THREADS", "0")


@pytest.fixture(scope="session")
def photo() -> torch.Tensor:
    """A real photo (scikit-image's astronaut), float RGB (1, 3, 512, 512) in [0, 1]."""
    return torch.from_numpy(np.ascontiguousarray(data.astronaut())).permute(2, 0, 1)[None].float() / 255.0


# (conv index, in, out, kernel) of R2D2's Quad_L2Net at mchan=4, dim=128
R2D2_CONVS = [(0, 3, 32, 3), (3, 32, 32, 3), (6, 32, 64, 3), (9, 64, 64, 3), (12, 64, 128, 3), (15, 128, 128, 3),
              (18, 128, 128, 2), (20, 128, 128, 2), (22, 128, 128, 2)]  # fmt: skip
R2D2_BNS = [(1, 32), (4, 32), (7, 64), (10, 64), (13, 128), (16, 128), (19, 128), (21, 128)]


@pytest.fixture
def r2d2_state_dict() -> dict[str, torch.Tensor]:
    """A state dict in the exact key layout and shapes of R2D2's r2d2_WASF_N16.pt."""
    state = {}
    for index, cin, cout, kernel in R2D2_CONVS:
        state[f"module.ops.{index}.weight"] = torch.randn(cout, cin, kernel, kernel)
        state[f"module.ops.{index}.bias"] = torch.randn(cout)
    for index, channels in R2D2_BNS:
        state[f"module.ops.{index}.running_mean"] = torch.randn(channels)
        state[f"module.ops.{index}.running_var"] = torch.rand(channels) + 0.5
        state[f"module.ops.{index}.num_batches_tracked"] = torch.tensor(1000)
    state["module.clf.weight"], state["module.clf.bias"] = torch.randn(2, 128, 1, 1), torch.randn(2)
    state["module.sal.weight"], state["module.sal.bias"] = torch.randn(1, 128, 1, 1), torch.randn(1)
    return state
