"""The optimality check of claim 5: each final policy of a run scored on the true MDP.

`optimality_table` is the computation (value iteration, exact policy evaluation and Monte
Carlo gains from `envs.mdp`); `kshare_torch.report` only formats its table and
`kshare_torch.analysis.claims` tests claim 5 on it.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import numpy as np
import pandas as pd

from envs import load_map, mdp
from kshare_torch.analysis.claims import ordered_cases

MC_EPISODES = 200
"""Monte Carlo trials per (case, run, agent) for the epsilon-greedy gains of the optimality
table."""


def default_world_loader(config: Mapping) -> Any:
    """The run's World: `envs.load_map(config["map"], slip=config["slip"])`."""
    slip = config.get("slip")
    return load_map(config.get("map") or "puddle25", slip=0.2 if slip is None else float(slip))


def _cfg(config: Mapping, names: Sequence[str], default: Any) -> Any:
    """The first of `names` present in config (the trainer's field names are its own)."""
    for n in names:
        if n in config and config[n] is not None:
            return config[n]
    return default


def optimality_table(
    runs: Mapping[str, Any],
    world_loader: Callable[[Mapping], Any] = default_world_loader,
    cases: Sequence[str] | None = None,
    episodes: int = MC_EPISODES,
    seed: int = 0,
) -> pd.DataFrame:
    """Score each final greedy policy against the true MDP's optimum.

    Per case, run and agent: the greedy policy of the final q (ties split evenly) is
    evaluated exactly on the true MDP (expected puddle reward) from the agent's start,
    V_pi(start), against value iteration's V*(start); and the mean gain (reward sum / steps,
    the paper's measure) of the epsilon-greedy policy of the final q is estimated by Monte
    Carlo (seed + 1 + run) against that of the optimal q's epsilon-greedy policy (seed).

    Everything is computed in batches: the optimum once per (world, goal, settings) rather
    than per case, the exact values of all runs of an agent in one `mdp.evaluate_policies`
    (equal to `mdp.evaluate_policy` up to round-off, ~1e-12) and all Monte Carlo gains of a
    world in one `mdp.monte_carlo_gains` (the draws and numbers of `mdp.monte_carlo_gain`).

    Returns:
        one row per (case, run, agent): case, run, agent, v_pi, v_star, value_ratio
        (v_pi / v_star), gain_pi, gain_pi_se, gain_opt, gain_opt_se, gain_ratio.
    """
    worlds: dict[tuple, Any] = {}  # world key -> the first World loaded with that key
    sims: dict[tuple, list] = {}  # world key -> Monte Carlo jobs (policy, start, goal, cap, seed)
    mdps: dict[tuple, Any] = {}  # (world key, goal) -> TrueMDP
    optimum: dict[tuple, tuple[float, int]] = {}  # (world key, settings, start, goal) -> (V*, job)
    pending = []  # (row without gains, world key, job of the learned q, job of the optimum)

    def job(key: tuple, *spec) -> int:
        sims.setdefault(key, []).append(spec)
        return len(sims[key]) - 1

    for case in ordered_cases(list(runs) if cases is None else [c for c in cases if c in runs]):
        run = runs[case]
        cfg = run.config
        world = world_loader(cfg)
        wkey = mdp.world_key(world)
        world = worlds.setdefault(wkey, world)
        width = int(cfg["width"])
        gamma = float(_cfg(cfg, ("gamma",), 0.95))
        eps = float(_cfg(cfg, ("epsilon", "eps"), 0.1))
        cap = int(_cfg(cfg, ("step_cap", "max_steps", "cap"), 5000))
        q_all = run.final["q"]
        q_all = q_all.numpy() if hasattr(q_all, "numpy") else np.asarray(q_all)  # [R, A, S, 4]
        for a, (sx, sy, gx, gy) in enumerate(cfg["agents"]):
            start, goal = sy * width + sx, gy * width + gx
            if (wkey, goal) not in mdps:
                mdps[(wkey, goal)] = mdp.build_mdp(world, goal)
            m = mdps[(wkey, goal)]
            okey = (wkey, gamma, eps, cap, start, goal)
            if okey not in optimum:
                q_star = mdp.optimal_q(world, goal, gamma)
                optimum[okey] = (
                    float(q_star[start].max()),
                    job(wkey, mdp.epsilon_greedy_policy(q_star, eps), start, goal, cap, seed),
                )
            v_star, opt_job = optimum[okey]
            q = q_all[:, a].astype(np.float64)  # [R, S, 4]
            v_pi = mdp.evaluate_policies(m, mdp.greedy_policy(q), gamma, block=world.width)
            eps_greedy = mdp.epsilon_greedy_policy(q, eps)
            for r in range(q.shape[0]):
                pending.append(
                    (
                        {
                            "case": case,
                            "run": r,
                            "agent": a,
                            "v_pi": float(v_pi[r, start]),
                            "v_star": v_star,
                        },
                        wkey,
                        job(wkey, eps_greedy[r], start, goal, cap, seed + 1 + r),
                        opt_job,
                    )
                )
    gains = {}
    for wkey, spec in sims.items():
        policies, starts, goals, caps, seeds = zip(*spec, strict=True)
        gains[wkey] = mdp.monte_carlo_gains(
            worlds[wkey], np.stack(policies), starts, goals, episodes, caps, seeds
        )
    rows = []
    for row, wkey, i, j in pending:
        mean, se = gains[wkey]
        g_pi, g_opt = float(mean[i]), float(mean[j])
        v_pi, v_star = row["v_pi"], row["v_star"]
        rows.append(
            {
                **row,
                "value_ratio": v_pi / v_star if v_star else math.nan,
                "gain_pi": g_pi,
                "gain_pi_se": float(se[i]),
                "gain_opt": g_opt,
                "gain_opt_se": float(se[j]),
                "gain_ratio": g_pi / g_opt if g_opt else math.nan,
            }
        )
    cols = [
        "case",
        "run",
        "agent",
        "v_pi",
        "v_star",
        "value_ratio",
        "gain_pi",
        "gain_pi_se",
        "gain_opt",
        "gain_opt_se",
        "gain_ratio",
    ]
    return pd.DataFrame(rows, columns=cols)


def snapshot_value_ratios(
    run: Any, world_loader: Callable[[Mapping], Any] = default_world_loader
) -> pd.DataFrame:
    """V_pi(start) / V*(start) of the greedy policy of every Q snapshot of one run folder.

    run: a loaded run whose final.pt has q_at [R, A, K, S, 4] and q_snapshot_trials (K
    trials; `--q-snapshot-trials`). Each snapshot's greedy policy (ties split evenly) is
    evaluated exactly on the true MDP, as in `optimality_table`.

    Returns: one row per (run, agent, trial): run, agent, trial, v_pi, v_star, value_ratio.
    """
    cfg, final = run.config, run.final
    if "q_at" not in final:
        raise ValueError(f"{run.path}: final.pt has no q_at (train with --q-snapshot-trials)")
    world = world_loader(cfg)
    width, gamma = int(cfg["width"]), float(_cfg(cfg, ("gamma",), 0.95))
    q_at = final["q_at"]
    q_at = q_at.numpy() if hasattr(q_at, "numpy") else np.asarray(q_at)  # [R, A, K, S, 4]
    trials = [int(t) for t in final["q_snapshot_trials"]]
    R, _, K = q_at.shape[:3]
    first = int(cfg.get("first_run", 0))
    parts = []
    mdps: dict[int, Any] = {}
    for a, (sx, sy, gx, gy) in enumerate(cfg["agents"]):
        start, goal = sy * width + sx, gy * width + gx
        if goal not in mdps:
            mdps[goal] = (mdp.build_mdp(world, goal), mdp.optimal_q(world, goal, gamma))
        m, q_star = mdps[goal]
        v_star = float(q_star[start].max())
        q = q_at[:, a].reshape(R * K, *q_at.shape[3:]).astype(np.float64)
        v = mdp.evaluate_policies(m, mdp.greedy_policy(q), gamma, block=world.width)[:, start]
        parts.append(
            pd.DataFrame(
                {
                    "run": np.repeat(np.arange(first, first + R), K),
                    "agent": a,
                    "trial": np.tile(trials, R),
                    "v_pi": v,
                    "v_star": v_star,
                    "value_ratio": v / v_star if v_star else math.nan,
                }
            )
        )
    return pd.concat(parts, ignore_index=True)


CE_TOL = 1e-6
"""Value iteration on a learned model stops when no value moves by more than this."""


def certainty_equivalence_table(
    run: Any, case: str, world_loader: Callable[[Mapping], Any] = default_world_loader
) -> pd.DataFrame:
    """Claim 5's certainty-equivalence control: is it the model or the Q-values that fall
    short of the optimum?

    Per run and agent of a case whose agents have their own models (groups none: each cell's
    count is the agent's own), value iteration on the agent's final learned model, and the
    greedy policy of the result scored on the true MDP from the agent's start (V_pi / V*),
    for the model as learned (P_hat from the counts, R_hat the sum of the reward averages)
    and with R_hat corrected for its zero start: an average of n observations by eq. 4
    holds (1 - eta^n) of their mean, so it is divided by that. Unobserved pairs stay in
    place with reward 0; the agent's goal ends an episode, as its known goal does.

    Returns one row per (run, agent): case, run, agent, v_star, ratio_q (the learned Q's
    greedy policy, as `optimality_table`), ratio_model, ratio_model_corrected.
    """
    cfg, final = run.config, run.final
    model = final.get("model") or {}
    if "count" not in model or "successor" not in model:
        raise ValueError(f"{case}: final.pt has no slot model to plan on")
    groups = np.asarray(model["group"])
    if any(len(set(g)) != len(g) for g in groups.tolist()):
        raise ValueError(f"{case}: its agents share models (the control needs their own)")
    world = world_loader(cfg)
    width = int(cfg["width"])
    gamma, eta = float(_cfg(cfg, ("gamma",), 0.95)), float(_cfg(cfg, ("eta",), 0.9))
    count = np.asarray(model["count"], np.float64)  # [R, G, S, 4, w]
    succ = np.asarray(model["successor"]).astype(np.int64)
    reward = np.asarray(model["common_reward"], np.float64).sum(-1)  # [R, G, S, 4, w]
    q_all = np.asarray(final["q"], np.float64)  # [R, A, S, 4]
    n_runs = count.shape[0]
    rows = []
    for a, (sx, sy, gx, gy) in enumerate(cfg["agents"]):
        start, goal = sy * width + sx, gy * width + gx
        g = groups[:, a]  # [R] each run's model of agent a
        n = count[np.arange(n_runs), g]  # [R, S, 4, w]
        s_next = np.where(succ[np.arange(n_runs), g] >= 0, succ[np.arange(n_runs), g], 0)
        r_task = np.asarray(model["task_reward"], np.float64)[:, a].sum(-1)
        r = reward[np.arange(n_runs), g] + r_task
        total = n.sum(-1, keepdims=True)
        prob = np.where(total > 0, n / np.maximum(total, 1), 0.0)
        true = mdp.build_mdp(world, goal)
        v_star = float(mdp.optimal_q(world, goal, gamma)[start].max())
        ratios = {}
        for name, r_hat in (("model", r), ("model_corrected", r / np.where(n > 0, 1 - eta**n, 1))):
            q = _plan(prob, s_next, (prob * r_hat).sum(-1), goal, gamma)
            v = mdp.evaluate_policies(true, mdp.greedy_policy(q), gamma, block=world.width)
            ratios[name] = v[:, start] / v_star
        v_q = mdp.evaluate_policies(true, mdp.greedy_policy(q_all[:, a]), gamma, block=world.width)
        for run_i in range(n_runs):
            rows.append(
                {
                    "case": case,
                    "run": run_i,
                    "agent": a,
                    "v_star": v_star,
                    "ratio_q": float(v_q[run_i, start] / v_star),
                    "ratio_model": float(ratios["model"][run_i]),
                    "ratio_model_corrected": float(ratios["model_corrected"][run_i]),
                }
            )
    return pd.DataFrame(rows)


def _plan(prob, s_next, r_sa, goal, gamma) -> np.ndarray:
    """Value iteration on learned models: prob, s_next [R, S, 4, w], r_sa [R, S, 4] the
    expected reward of each pair; V(goal) = 0. Returns q [R, S, 4]."""
    n_runs = prob.shape[0]
    rows = np.arange(n_runs)[:, None, None, None]
    q = np.zeros(r_sa.shape)
    for _ in range(100_000):
        v = q.max(-1)
        v[:, goal] = 0.0
        q_new = r_sa + gamma * (prob * v[rows, s_next]).sum(-1)
        if np.abs(q_new - q).max() < CE_TOL:
            return q_new
        q = q_new
    raise RuntimeError("value iteration on the learned model did not converge")
