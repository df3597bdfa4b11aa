import numpy as np
import pytest
import torch
from skimage import data


@pytest.fixture(autouse=True)
def _seed() -> None:
    torch.manual_seed(0)


@pytest.fixture(scope="session")
def photo() -> torch.Tensor:
    """A real photo (scikit-image's astronaut), float RGB (1, 3, 512, 512) in [0, 1]."""
    return torch.from_numpy(np.ascontiguousarray(data.astronaut())).permute(2, 0, 1)[None].float() / 255.0
