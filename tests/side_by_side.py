"""The reference loop (kshare_torch/reference.py) held against the torch engine, tick by tick.

`run_side_by_side` steps a `Batch` and a `Reference` together and, after every tick,
`assert_same_state` compares Q, the trials done, every trial record, the model (counts and
both R_hat, in the dense layout via `model_tables`, for either storage) and Dyna-Q's last
observations. The comparison is bitwise, except with `exact=False`, where two members of a
group update one R_hat cell in the same tick (the batch's closed form of eq. 4 against the
sequential updates of the reference, within RTOL / ATOL).
"""

from __future__ import annotations

import numpy as np

from kshare_torch.reference import F32, Reference
from trainers.engine import Batch


def model_tables(model) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A batch model's (counts [G, S, 4, S], common R_hat [G, S, 4, S], task R_hat
    [N, S, 4, S]) in the dense layout, for either storage (first reward kind of each sort)."""
    S, G, N = model.n_states, model.n_groups, model.n_agents
    counts = model.counts().cpu().numpy()
    w = model.n_successors
    common = model.common[:-1, 0].view(G, S, 4, w).cpu().numpy()
    task = model.task[:-1, 0].view(N, S, 4, w).cpu().numpy()
    if w == S and not hasattr(model, "successor"):
        return counts, common, task
    succ = model.successor[:-1].view(G, S, 4, w).cpu().numpy()
    group = model.group.cpu().numpy()
    dense_common = np.zeros((G, S, 4, S), dtype=F32)
    dense_task = np.zeros((N, S, 4, S), dtype=F32)
    for g, s, a, k in zip(*np.nonzero(succ >= 0), strict=True):
        dense_common[g, s, a, succ[g, s, a, k]] = common[g, s, a, k]
    for n in range(N):
        gs = succ[group[n]]
        for s, a, k in zip(*np.nonzero(gs >= 0), strict=True):
            dense_task[n, s, a, gs[s, a, k]] = task[n, s, a, k]
    return counts, dense_common, dense_task


RTOL, ATOL = 1e-5, 1e-4
"""Tolerance of R_hat and Q where group members update one EMA cell in the same tick (the
batch's closed form of eq. 4 against the reference's sequential updates, |values| <= 200)."""


def assert_same_state(batch, ref: Reference, exact: bool, where: str = "") -> None:
    """Compare a Batch of one config with the reference: Q, trials, metrics, models."""
    q_b, q_r = batch.learner.q.cpu().numpy(), ref.q_table()
    if exact:
        np.testing.assert_array_equal(q_b, q_r, err_msg=f"Q {where}")
    else:
        np.testing.assert_allclose(q_b, q_r, rtol=RTOL, atol=ATOL, err_msg=f"Q {where}")
    done = ref.trials_done()
    assert batch.state["trials_done"].tolist() == done, f"trials done {where}"
    for n, ag in enumerate(ref.agents):
        np.testing.assert_array_equal(
            batch.metrics[n, : done[n]].cpu().numpy(),
            np.array(ag.trials, dtype=np.float64).reshape(-1, 6),
            err_msg=f"trial metrics of row {n} {where}",
        )
    if ref.kshare:
        counts, common, task = model_tables(batch.learner.model)
        np.testing.assert_array_equal(counts, ref.counts(), err_msg=f"counts {where}")
        check = (
            np.testing.assert_array_equal
            if exact
            else (
                lambda a, b, err_msg: np.testing.assert_allclose(
                    a, b, rtol=RTOL, atol=ATOL, err_msg=err_msg
                )
            )
        )
        check(common, ref.common_rewards(), err_msg=f"common R_hat {where}")
        np.testing.assert_array_equal(task, ref.task_rewards(), err_msg=f"goal R_hat {where}")
    if ref.cfg.learner == "dyna":
        d, S = batch.learner.model, ref.n_states
        assert d.n_visited.tolist() == [len(ag.visited) for ag in ref.agents]
        nxt, rew = d.next_state.view(-1, S, 4), d.reward.view(-1, S, 4)
        term = d.terminal.view(-1, S, 4)
        for n, ag in enumerate(ref.agents):
            order = d.visited[n, : len(ag.visited)].tolist()
            assert order == [s * 4 + a for s, a in ag.visited], f"first-visit order {where}"
            for (s, a), (s_next, r, t) in ag.last.items():
                assert (int(nxt[n, s, a]), float(rew[n, s, a]), bool(term[n, s, a])) == (
                    s_next,
                    float(r),
                    t,
                ), f"Dyna-Q model of row {n} at {(s, a)} {where}"


def run_side_by_side(cfg, world, ticks: int, exact: bool):
    """Step a batch and the reference together, comparing after every tick."""
    cfg = cfg.resolved()
    batch = Batch([cfg], world=world)
    ref = Reference(cfg, world, batch.streams)
    for t in range(ticks):
        batch.step()
        ref.step()
        assert_same_state(batch, ref, exact, where=f"after tick {t}")
    return batch, ref
