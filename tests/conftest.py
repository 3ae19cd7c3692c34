import os

import pytest
import torch

os.environ.setdefault("MPLBACKEND", "Agg")


@pytest.fixture(autouse=True)
def _seed():
    import pyro

    pyro.set_rng_seed(0)
    pyro.clear_param_store()
    yield
