import os

import pytest
import torch

os.environ.setdefault("MPLBACKEND", "Agg")

# The tests run many small tensor operations: torch's intra-op thread pool makes them slower,
# not faster, and under pytest-xdist every worker already occupies a core.
torch.set_num_threads(1)
os.environ.setdefault("OMP_NUM_THREADS", "1")


@pytest.fixture(autouse=True)
def _seed():
    import pyro

    pyro.set_rng_seed(0)
    pyro.clear_param_store()
    yield
