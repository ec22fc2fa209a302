"""Test-wide settings and shared fixtures."""

import matplotlib
import pytest
import torch

from tests.fixtures import TINY_MAP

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
