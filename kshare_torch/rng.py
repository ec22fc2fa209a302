"""Counter-based random streams: every uniform is a hash of (seed, run, agent, tick, purpose).

A run's draws never depend on what else is in the batch, so run r of a 16-run sweep follows
exactly the trajectory of the same run alone. The hash is integer tensor arithmetic, the same
on CPU and CUDA, and the tick counter is the whole generator state, so a checkpoint needs no
generator snapshot.

The mixer is a 32-bit integer hash (the "hash32" finaliser of T. Mueller) computed in int64
with every product below 2**63, so nothing overflows on any device.
"""

from __future__ import annotations

import torch

from envs.world import N_DRAWS

# The purposes of a row's uniforms in one tick (the columns of `Streams.uniforms`); a
# learner's own draws (Dyna-Q's planning) follow from U_PLAN.
U_CHOICE, U_EXPLORE, U_ACTION, U_TIE, U_WORLD, U_MODEL = 0, 1, 2, 3, 4, 4 + N_DRAWS
U_PLAN = U_MODEL + 1

MASK = 0xFFFFFFFF
MULT = 0x45D9F3B
TICK_SALT = 0x2545F491
PURPOSE_SALT = 0x68E31DA4


def mix32(x: torch.Tensor) -> torch.Tensor:
    """Hash int64 values in [0, 2**32) to int64 values in [0, 2**32). Its twin of one value is
    `mix32_int` (compiled: `kshare_torch.compiled.mix32_one`)."""
    x = x ^ (x >> 16)
    x = (x * MULT) & MASK
    x = x ^ (x >> 16)
    x = (x * MULT) & MASK
    return x ^ (x >> 16)


def mix32_int(x: int) -> int:
    """`mix32` of one integer: scalars such as the tick (no tensor op per tick), and, compiled,
    every draw of the fused engine (`kshare_torch.compiled.mix32_one`)."""
    x &= MASK
    x ^= x >> 16
    x = (x * MULT) & MASK
    x ^= x >> 16
    x = (x * MULT) & MASK
    return x ^ (x >> 16)


def tick_salt(tick: int) -> int:
    """The hash of a tick that every row's draws of that tick mix in (compiled twin:
    `kshare_torch.compiled.tick_salt`)."""
    return mix32_int(tick * TICK_SALT + 7)


class Streams:
    """The random streams of a batch of agents.

    Args:
        seed: the experiment seed.
        run: [N] long, the run index of each agent row.
        agent: [N] long, the agent index of each row within its run.
        n_purposes: how many uniforms each row draws per tick.

    Examples:
        >>> s = Streams(0, torch.tensor([0, 0, 1]), torch.tensor([0, 1, 0]), n_purposes=3)
        >>> u = s.uniforms(tick=0)  # [3, 3] in [0, 1)
        >>> bool(((u >= 0) & (u < 1)).all())
        True
    """

    def __init__(self, seed: int, run: torch.Tensor, agent: torch.Tensor, n_purposes: int):
        key = mix32(torch.full_like(run, mix32_int(seed)) ^ (run & MASK))
        self.key = mix32(key ^ (agent & MASK))  # [N]
        purposes = torch.arange(n_purposes, device=run.device)
        self.purpose_key = mix32((purposes * PURPOSE_SALT + 1) & MASK)  # [P]
        self.n_purposes = n_purposes

    def uniforms(self, tick: int) -> torch.Tensor:
        """[N, P] float32 uniforms in [0, 1) for this tick (24 bits of resolution)."""
        return self.uniforms_block(tick, 1)[0]

    def uniforms_block(
        self, tick: int, n_ticks: int, key: torch.Tensor | None = None
    ) -> torch.Tensor:
        """[n_ticks, n, P] uniforms of ticks tick..tick+n_ticks-1; block[i] == uniforms(tick+i).

        One call per block instead of per tick: the hash is ~25 tensor ops, so the trainer
        draws many ticks at once (the values are the same element by element; compiled twin:
        `kshare_torch.compiled.uniforms_block`).
        key: [n] the rows' keys (a subset of `self.key`, which the trainer keeps per row);
        default every row's.
        """
        key = self.key if key is None else key
        salts = torch.tensor([tick_salt(tick + i) for i in range(n_ticks)], device=key.device)
        base = mix32(key[None, :] ^ salts[:, None])  # [T, N]
        bits = mix32(base[:, :, None] ^ self.purpose_key)  # [T, N, P]
        return (bits >> 8).float() * (1.0 / (1 << 24))
