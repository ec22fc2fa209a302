"""Test-wide settings."""

import matplotlib
import torch

matplotlib.use("Agg")
# The batched tick is many small ops; intra-op threads only add barrier waits (several times
# slower when two pytest workers share two cores), so tests run single-threaded like the CLI.
torch.set_num_threads(1)
