"""kshare_torch: multi-agent reinforcement learning with knowledge sharing (Ito et al., 2003).

The package holds the learners, the shared models, the random streams, the true-MDP tools,
the statistics, the figures and the report. The world lives in `envs`, the trainers and the
CLI in `trainers`.
"""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("kshare_torch")
except PackageNotFoundError:  # running from a source tree that is not installed
    __version__ = "0.0.0"

from kshare_torch.runs import Run, RunFolderError, load_run  # noqa: E402

__all__ = ["Run", "RunFolderError", "__version__", "load_run"]
