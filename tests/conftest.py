"""Test-wide settings and shared fixtures."""

import os

# OpenMP's threads (the fused engine's numba blocks, torch in the processes tests start) spin
# after each parallel region by default, on the core the other pytest worker needs; they wait
# asleep instead. Set before torch loads the OpenMP runtime; the processes inherit it.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import matplotlib  # noqa: E402
import pytest  # noqa: E402
import torch  # noqa: E402

from tests.fixtures import TINY_MAP  # noqa: E402

matplotlib.use("Agg")
# The batched tick is many small ops; intra-op threads only add barrier waits (several times
# slower when two pytest workers share two cores), so tests run single-threaded like the CLI.
torch.set_num_threads(1)


@pytest.fixture
def tiny_map(tmp_path) -> str:
    """The path of a map file holding `TINY_MAP` (5 x 3, three puddles)."""
    path = tmp_path / "tiny.txt"
    path.write_text(TINY_MAP)
    return str(path)
