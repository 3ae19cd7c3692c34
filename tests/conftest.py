import os

import pytest
import torch

os.environ.setdefault("MPLBACKEND", "Agg")

# The tests run many small tensor operations: torch's intra-op thread pool makes them slower,
# not faster, and under pytest-xdist every worker already occupies a core.
torch.set_num_threads(1)
os.environ.setdefault("OMP_NUM_THREADS", "1")

# Property tests draw the same examples on every run (CI included), so a run's result does not
# depend on luck; HYPOTHESIS_PROFILE=explore draws fresh random examples (tests/fuzz also has
# PGM_FUZZ_LONG for long runs).
from hypothesis import settings as _hypothesis_settings  # noqa: E402

_hypothesis_settings.register_profile("ci", derandomize=True, database=None, print_blob=True)
_hypothesis_settings.register_profile("explore", derandomize=False)
_hypothesis_settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "ci"))


@pytest.fixture(autouse=True)
def _seed():
    import pyro

    pyro.set_rng_seed(0)
    pyro.clear_param_store()
    yield


def pytest_collection_modifyitems(config, items):
    """Run the tests marked slow first: under pytest-xdist a long test that starts last keeps one
    core busy while the other has nothing left to do, so starting them early shortens the run.
    The order within each group is unchanged (a stable sort), so it is the same on every worker."""
    items.sort(key=lambda item: item.get_closest_marker("slow") is None)
