import os

import pytest
import torch

os.environ.setdefault("MPLBACKEND", "Agg")

# Under pytest-xdist every worker already occupies a core; torch's intra-op thread pool on top
# of that makes the many small tensor operations of the tests much slower, not faster.
if os.environ.get("PYTEST_XDIST_WORKER"):
    torch.set_num_threads(1)
    os.environ.setdefault("OMP_NUM_THREADS", "1")


@pytest.fixture(autouse=True)
def _seed():
    import pyro

    pyro.set_rng_seed(0)
    pyro.clear_param_store()
    yield
