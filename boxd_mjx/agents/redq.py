"""REDQ (Chen et al., 2021) at update-to-data ratio 1: SAC with an N-critic ensemble whose target is the
min over M distinct, randomly chosen members, and whose actor climbs the mean of all N.

At UTD 1 nothing else differs from SAC (same temperature, same entropy term in the target, same polyak
targets), so this module holds only what differs: the random-subset target reduction and the REDQ
defaults (N = 10, M = 2, mean actor reduction). `init`, `update` and `act` are SAC's, run on a
`SACConfig` built by `default_config`.

The subset is drawn once per update (one subset for the whole minibatch, as in the REDQ reference
code), uniformly over the C(N, M) subsets, from the key the target reduction is handed.
"""
from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from boxd_mjx.agents import networks as nets
from boxd_mjx.agents import sac

NUM_CRITICS = 10
SUBSET_SIZE = 2

SACConfig = sac.SACConfig
SACState = sac.SACState
init = sac.init
update = sac.update
act = sac.act


def subset_indices(key: jax.Array, num_critics: int, subset_size: int) -> jax.Array:
    """`subset_size` distinct member indices, every subset equally likely (a random permutation's head)."""
    return jax.random.permutation(key, num_critics)[:subset_size]


@dataclasses.dataclass(frozen=True)
class RandomSubsetMin:
    """Target reduction: min over a random `subset_size` of the members (each first averaged over samples).

    A frozen dataclass, so configs holding it compare by value and never trigger a recompile.
    """

    subset_size: int = SUBSET_SIZE

    def __call__(self, q_next: jax.Array, key: jax.Array) -> jax.Array:
        member_values = jnp.mean(q_next, axis=1)  # [E, B]
        chosen = subset_indices(key, member_values.shape[0], self.subset_size)
        return jnp.min(member_values[chosen], axis=0)


def default_config() -> sac.SACConfig:
    """SAC's SPEC §2 defaults with N = 10 plain critics, the M = 2 subset-min target, and a mean actor."""
    return sac.SACConfig(
        num_critics=NUM_CRITICS,
        target_reduction=RandomSubsetMin(SUBSET_SIZE),
        actor_reduction=nets.actor_mean,
    )
