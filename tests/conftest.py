import os
from pathlib import Path

import pytest
import torch

import open_liv

SHARED_DATA = Path(os.environ.get("OPEN_LIV_SHARED", Path(__file__).resolve().parents[2] / "shared")) / "data"
EPIC_FRAMES = SHARED_DATA / "epic_open_microwave"


@pytest.fixture(autouse=True)
def _seed():
    torch.manual_seed(0)


@pytest.fixture(scope="session")
def tiny_rn():
    """A randomly initialised tiny-rn in fp32, eval mode (shared: tests must not modify it)."""
    torch.manual_seed(1234)
    return open_liv.create_model("tiny-rn", precision="fp32")


@pytest.fixture
def epic_frames():
    if not EPIC_FRAMES.is_dir():
        pytest.skip("../shared/data/epic_open_microwave is not present")
    return sorted(EPIC_FRAMES.glob("frame_*.jpg"))
