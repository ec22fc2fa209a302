"""The progress bar's estimate of the time left (trainers/progress.py)."""

import pytest

from trainers import progress as progress_module
from trainers.progress import Progress


class Clock:
    def __init__(self):
        self.now = 0.0

    def __call__(self):
        return self.now


@pytest.fixture
def clock(monkeypatch):
    c = Clock()
    monkeypatch.setattr(progress_module.time, "perf_counter", c)
    return c


def _feed(bar, clock, start_time, start_done, seconds, per_second):
    for t in range(1, seconds + 1):
        clock.now = start_time + t
        bar(start_done + per_second * t, 0, 0)


def test_no_estimate_until_the_rate_is_measured_then_the_recent_rate(clock):
    bar = Progress(1000, "t", enabled=False)
    bar.start_batch()
    clock.now = 1.0
    bar(10, 0, 0)  # 1% of the work
    assert bar.left() == "left: measuring"
    # 20 trials in the first 10 s, then 10 trials/s for 40 s: 580 left at the recent rate
    # is 58 s (the mean rate since the start, 8.4/s, would say 69 s).
    clock.now = 10.0
    bar(20, 0, 0)
    _feed(bar, clock, 10.0, 20, 40, 10)
    assert bar.left() == "left ~00:58"


def test_a_compile_is_not_training_time(clock):
    bar = Progress(1000, "t", enabled=False)
    with bar.compiling("KShareTables"):
        clock.now = 100.0  # a long compile
    bar.start_batch()
    _feed(bar, clock, 100.0, 0, 50, 10)  # 10 trials/s after it
    assert bar.left() == "left ~00:50"


def test_trials_of_a_dearer_batch_weigh_more(clock):
    # 500 cheap trials (weight 1) then 500 dear ones (weight 9): work 5000
    bar = Progress(1000, "t", enabled=False, work=5000.0)
    bar.start_batch(1.0)
    _feed(bar, clock, 0.0, 0, 50, 10)  # 500 work units in 50 s
    bar.start_batch(9.0)
    _feed(bar, clock, 50.0, 0, 30, 1)  # 9 work units/s: 30 trials, 270 units
    # 4230 units left at the last 30 s's 9 units/s = 470 s
    assert bar.left() == "left ~07:50"


def test_a_real_step_budget_is_counted_in_real_steps(tmp_path, monkeypatch):
    import trainers.run
    from trainers.config import TrainConfig
    from trainers.progress import Progress

    seen = {}

    class Recording(Progress):
        def close(self):
            seen.update(n=self.n, total=self.bar.total, unit=self.bar.unit)
            super().close()

    monkeypatch.setattr(trainers.run, "Progress", Recording)
    cfg = TrainConfig(learner="q", map="maze9", agents="0,0:8,8;8,8:0,0", runs=2,
                      real_steps=120).resolved()  # fmt: skip
    trainers.run.train_many([cfg], [tmp_path / "r"], progress=True)
    # Every agent makes exactly its budget; `trials` is only the bound the records hold.
    assert seen == {"n": 2 * 2 * 120, "total": 2 * 2 * 120, "unit": "real step"}
