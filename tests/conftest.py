import numpy as np
import pytest
import torch

from catok import get_preset
from catok.data import load_data
from catok.train import train

torch.set_num_threads(1)


@pytest.fixture(scope="session")
def mt10():
    return load_data("metaworld-mt10")


@pytest.fixture(scope="session")
def tiny_trained(mt10, tmp_path_factory):
    """A tiny CATok trained briefly on the bundled data (shared by the tests that only read it)."""
    preset = get_preset("tiny")
    out = tmp_path_factory.mktemp("tiny_tok")
    cfg = preset.train.replace(steps=60, eval_every=60, save_every=60)
    return train(mt10, preset.model, cfg, out, progress=False)


@pytest.fixture
def rng():
    return np.random.default_rng(0)
