"""Learned policies that leave the run directory: export at every evaluation, load anywhere.

A run's `policy/` holds the deterministic task actor of every seed (and, for BOXD, the explore
actor), without critics, optimiser moments or the replay buffer:

    policy/policy.json     task, algorithm, seeds, step, obs and action sizes, the actor's shape
    policy/actors.msgpack  flax msgpack of {"task": params, "explore": params}, leaves [seeds, ...]

    from boxd_mjx.training import policy
    p = policy.load("runs/cheetah-run_boxd-td3_.../")     # a run directory or its policy/
    action = p.act(obs, seed=p.seeds[0])                  # numpy obs -> numpy action in [-1, 1]

`load` and `act` run on the CPU and need neither a GPU nor anything of the run but these two files.
The actor is rebuilt from `boxd_mjx.agents.networks`, the very module the learner trained, so the action is
the one the trainer's evaluation takes (TD3: tanh of the MLP; SAC/REDQ/OAC: tanh of the Gaussian's
mean; BRO/TOP: tanh of the conservative actor's mean). DERL's and BOXD's policies are their base's.
"""
from __future__ import annotations

import dataclasses
import json
import os
from typing import Any, Optional

import numpy as np

POLICY_DIR = "policy"
META_FILE = "policy.json"
PARAMS_FILE = "actors.msgpack"
FORMAT = 1

# The actor each base algorithm trains, by the name of its `boxd_mjx.agents.networks` module (OAC trains
# SAC's actor and only shifts its exploring action; TOP is BRO with plain MLPs).
ACTOR_KINDS = {"td3": "DeterministicActor", "sac": "TanhGaussianActor", "redq": "TanhGaussianActor",
               "oac": "TanhGaussianActor", "bro": "BroActor", "top": "BroActor"}


class PolicyError(ValueError):
    """A path holds no policy, or one this version cannot read."""


def base_algo(algo: str) -> str:
    """The algorithm whose actor `algo` trains: BOXD's and DERL's base, BRO for bro-boxd."""
    return algo.removeprefix("boxd-").removeprefix("derl-").removesuffix("-boxd")


def actor_shape(learner_config: Any) -> dict:
    """The task actor's shape settings of a learner config: its hidden sizes, and for BRO's actor
    whether it is a residual BroNet (a dual learner's task config; OAC's SAC config)."""
    config = getattr(learner_config, "task", learner_config)
    config = getattr(config, "sac", config)
    shape = {"hidden_sizes": tuple(config.actor_hidden_sizes)}
    if hasattr(config, "residual"):
        shape["residual"] = bool(config.residual)
    return shape


def actor_params(learner_state: Any, explore: bool = False) -> Any:
    """The actor parameters of one seed's learner state (a BOXD state's task or explore learner)."""
    if hasattr(learner_state, "task"):  # BOXD, fused or not
        learner_state = learner_state.explore if explore else learner_state.task
    elif explore:
        raise ValueError("a single-policy learner has no explore actor")
    return learner_state.actor.params


def actors_of(learner_states: Any, dual: bool) -> dict:
    """{"task": params[, "explore": params]} of learner states with a leading seed axis."""
    import jax

    actors = {"task": jax.vmap(actor_params)(learner_states)}
    if dual:
        actors["explore"] = jax.vmap(lambda s: actor_params(s, explore=True))(learner_states)
    return actors


def export(directory: str, actors: dict, *, task: str, algo: str, seeds: list[int], step: int,
           obs_size: int, action_size: int, hidden_sizes: tuple[int, ...], residual: Optional[bool] = None) -> str:
    """Writes `directory/policy/` from `actors_of` the seeds' learner states (host arrays of the
    real seeds). Each file is written to a fresh temporary name and renamed into place, so a reader
    never sees half a policy. Returns the policy directory."""
    import jax
    from flax import serialization

    from boxd_mjx.training import metrics as metrics_lib

    actors = jax.tree_util.tree_map(lambda x: np.asarray(x, np.float32), actors)
    meta = {
        "format": FORMAT, "task": task, "algo": algo, "actor": ACTOR_KINDS[base_algo(algo)],
        "hidden_sizes": list(hidden_sizes), "obs_size": int(obs_size), "action_size": int(action_size),
        "seeds": [int(s) for s in seeds], "step": int(step), "actors": sorted(actors),
    }
    if residual is not None:  # BRO's actor: a BroNet or (TOP) a plain MLP trunk
        meta["residual"] = bool(residual)
    out = os.path.join(directory, POLICY_DIR)
    os.makedirs(out, exist_ok=True)
    metrics_lib.write_bytes(os.path.join(out, PARAMS_FILE), serialization.msgpack_serialize(actors))
    metrics_lib.write_json(os.path.join(out, META_FILE), meta)  # last: it names what the params hold
    return out


@dataclasses.dataclass
class Policy:
    """The deterministic policies of a run's seeds, on the CPU."""

    task: str
    algo: str
    seeds: tuple[int, ...]
    step: int
    obs_size: int
    action_size: int
    meta: dict
    params: dict  # {"task": tree, "explore": tree}, numpy leaves [seeds, ...]

    def __post_init__(self):
        import jax

        from boxd_mjx.agents import networks

        shape = {"hidden_sizes": tuple(self.meta["hidden_sizes"])}
        if "residual" in self.meta:
            shape["residual"] = bool(self.meta["residual"])
        module = getattr(networks, self.meta["actor"])(action_size=self.action_size, **shape)

        def action(params, obs):
            out = module.apply(params, obs)
            return out if self.meta["actor"] == "DeterministicActor" else jax.numpy.tanh(out[0])

        self._cpu = jax.devices("cpu")[0]
        self._action = jax.jit(action)
        self._index = {s: i for i, s in enumerate(self.seeds)}
        self._placed: dict = {}

    @property
    def has_explore(self) -> bool:
        return "explore" in self.params

    def _seed_params(self, seed: int, which: str):
        import jax

        if seed not in self._index:
            raise KeyError(f"seed {seed} is not in this policy; its seeds are {list(self.seeds)}")
        if which not in self.params:
            raise KeyError(f"this {self.algo} policy has no {which!r} actor; it has {sorted(self.params)}")
        if (seed, which) not in self._placed:
            i = self._index[seed]
            tree = jax.tree_util.tree_map(lambda x: x[i], self.params[which])
            self._placed[(seed, which)] = jax.device_put(tree, self._cpu)
        return self._placed[(seed, which)]

    def act(self, obs: np.ndarray, seed: int, explore: bool = False) -> np.ndarray:
        """The deterministic action (in [-1, 1]) of `seed`'s task actor, or its explore actor, for
        `obs` of shape [obs_size] or a batch [n, obs_size]."""
        import jax

        obs = np.asarray(obs, np.float32)
        if obs.shape[-1] != self.obs_size or obs.ndim not in (1, 2):
            raise ValueError(f"obs of shape {obs.shape}: this policy takes [{self.obs_size}] or [n, {self.obs_size}]")
        params = self._seed_params(int(seed), "explore" if explore else "task")
        with jax.default_device(self._cpu):
            action = self._action(params, jax.device_put(obs, self._cpu))
        return np.asarray(action, np.float64)


def policy_dir(path: str) -> str:
    """`path` itself if it holds policy.json, else `path/policy`."""
    if os.path.isfile(os.path.join(path, META_FILE)):
        return path
    inner = os.path.join(path, POLICY_DIR)
    if os.path.isfile(os.path.join(inner, META_FILE)):
        return inner
    raise PolicyError(f"{path!r} holds no policy: expected {META_FILE} there or in {os.path.join(path, POLICY_DIR)}")


def load(path: str) -> Policy:
    """The policy in a run directory or a policy directory (see the module docstring)."""
    from flax import serialization

    directory = policy_dir(path)
    with open(os.path.join(directory, META_FILE)) as f:
        meta = json.load(f)
    if meta.get("format") != FORMAT:
        raise PolicyError(f"{directory}: policy format {meta.get('format')!r}; this version reads format {FORMAT}")
    if meta.get("actor") not in ACTOR_KINDS.values():
        raise PolicyError(f"{directory}: unknown actor {meta.get('actor')!r}; known: {sorted(set(ACTOR_KINDS.values()))}")
    with open(os.path.join(directory, PARAMS_FILE), "rb") as f:
        params = serialization.msgpack_restore(f.read())
    seeds = tuple(int(s) for s in meta["seeds"])
    for which, tree in params.items():
        import jax

        sizes = {np.shape(leaf)[0] for leaf in jax.tree_util.tree_leaves(tree)}
        if sizes != {len(seeds)}:
            raise PolicyError(f"{directory}: the {which} actor's leaves have seed axes {sorted(sizes)}, "
                              f"but {META_FILE} lists {len(seeds)} seeds")
    return Policy(task=meta["task"], algo=meta["algo"], seeds=seeds, step=int(meta["step"]),
                  obs_size=int(meta["obs_size"]), action_size=int(meta["action_size"]), meta=meta, params=params)


def latest_step(path: str) -> Optional[int]:
    """The step of the policy saved in `path` (a run or policy directory), or None if there is none."""
    try:
        with open(os.path.join(policy_dir(path), META_FILE)) as f:
            return int(json.load(f)["step"])
    except (PolicyError, OSError, KeyError, ValueError):
        return None
