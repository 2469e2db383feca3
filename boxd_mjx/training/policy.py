"""Learned policies that leave the run directory: export at every evaluation, load anywhere.

A run's `policy/` holds the deterministic task actor of every seed (and, for BOXD, the explore
actor), without critics, optimiser moments or the replay buffer:

    policy/policy.json     task, algorithm, seeds, step, obs and action sizes, the actor's shape, the
                           run's identity (its config's computation-defining settings), a hash of
                           every array and one of the record itself
    policy/actors.msgpack  flax msgpack of {"task": params, "explore": params}, leaves [seeds, ...]

    from boxd_mjx.training import policy
    p = policy.load("runs/cheetah-run_boxd-td3_.../")     # a run directory or its policy/
    action = p.act(obs, seed=p.seeds[0])                  # numpy obs -> numpy action in [-1, 1]

`load` and `act` run on the CPU and need neither a GPU nor anything of the run but these two files.
`load` refuses (PolicyError, naming the file) a record or an array that changed since export, arrays
that do not fit the actor the record names, and a policy inside a run directory whose config.json
is another run's (task, algorithm or seeds). A policy written before hashes were recorded (format 1)
loads with `verified` False, after the same shape and run checks.
The actor is rebuilt from `boxd_mjx.agents.networks`, the very module the learner trained, so the action is
the one the trainer's evaluation takes (TD3: tanh of the MLP; SAC/REDQ/OAC: tanh of the Gaussian's
mean; BRO/TOP: tanh of the conservative actor's mean). DERL's and BOXD's policies are their base's.
"""
from __future__ import annotations

import dataclasses
import os
from typing import Any, Mapping, Optional

import numpy as np

from boxd_mjx.training import files

POLICY_DIR = "policy"
META_FILE = "policy.json"
PARAMS_FILE = "actors.msgpack"
FORMAT = 2  # 2: array hashes, the run's identity and the record's own hash; 1 (read too): neither
READABLE_FORMATS = (1, 2)

# The actor each base algorithm trains, by the name of its `boxd_mjx.agents.networks` module (OAC trains
# SAC's actor and only shifts its exploring action; TOP is BRO with plain MLPs).
ACTOR_KINDS = {"td3": "DeterministicActor", "sac": "TanhGaussianActor", "redq": "TanhGaussianActor",
               "oac": "TanhGaussianActor", "bro": "BroActor", "top": "BroActor"}


class PolicyError(files.RunFileError):
    """A path holds no policy, or one this version cannot read, or one damaged or not its run's."""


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
           obs_size: int, action_size: int, hidden_sizes: tuple[int, ...], residual: Optional[bool] = None,
           run: Optional[dict] = None) -> str:
    """Writes `directory/policy/` from `actors_of` the seeds' learner states (host arrays of the
    real seeds); `run` is the run's identity (`TrainConfig.identity()`). Each file is written to a
    fresh temporary name and renamed into place, so a reader never sees half a policy. Returns the
    policy directory."""
    import jax
    from flax import serialization

    actors = jax.tree_util.tree_map(lambda x: np.asarray(x, np.float32), actors)
    meta = {
        "format": FORMAT, "task": task, "algo": algo, "actor": ACTOR_KINDS[base_algo(algo)],
        "hidden_sizes": list(hidden_sizes), "obs_size": int(obs_size), "action_size": int(action_size),
        "seeds": [int(s) for s in seeds], "step": int(step), "actors": sorted(actors),
        "run": dict(run) if run is not None else None,
        "hashes": {name: files.array_hash(x) for name, x in _flat(actors).items()},
    }
    if residual is not None:  # BRO's actor: a BroNet or (TOP) a plain MLP trunk
        meta["residual"] = bool(residual)
    meta["meta_hash"] = files.record_hash(meta)
    out = files.make_dir(os.path.join(directory, POLICY_DIR))
    files.write_bytes(os.path.join(out, PARAMS_FILE), serialization.msgpack_serialize(actors))
    files.write_json(os.path.join(out, META_FILE), meta)  # last: it names what the params hold
    return out


def _flat(tree: Any, prefix: str = "") -> dict[str, Any]:
    """{'task/params/Dense_0/kernel': array, ...} of a nested dict of arrays."""
    if not isinstance(tree, Mapping):
        return {prefix: tree}
    flat = {}
    for key in sorted(tree):
        flat.update(_flat(tree[key], f"{prefix}/{key}" if prefix else str(key)))
    return flat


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
    verified: bool = True  # False for a policy written before hashes were recorded (format 1)

    def __post_init__(self):
        import jax

        module = actor_module(self.meta)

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


def actor_module(meta: dict):
    """The flax module of the actor a policy record names."""
    from boxd_mjx.agents import networks

    shape = {"hidden_sizes": tuple(meta["hidden_sizes"])}
    if "residual" in meta:
        shape["residual"] = bool(meta["residual"])
    return getattr(networks, meta["actor"])(action_size=meta["action_size"], **shape)


REMEDY = "export it again from its run (a resume re-exports at its next evaluation), or copy an intact policy/"
# policy.json's fields and their types (every format)
META_FIELDS = {"task": str, "algo": str, "actor": str, "hidden_sizes": list, "obs_size": int, "action_size": int,
               "seeds": list, "step": int, "actors": list}


def load(path: str) -> Policy:
    """The policy in a run directory or a policy directory (see the module docstring); PolicyError
    naming the file if it is damaged, was changed, or is not its run directory's."""
    import jax
    from flax import serialization

    directory = policy_dir(path)
    meta_path, params_path = os.path.join(directory, META_FILE), os.path.join(directory, PARAMS_FILE)
    try:
        meta = files.read_json(meta_path, REMEDY)
    except files.RunFileError as error:
        raise PolicyError(str(error)) from None
    if meta.get("format") not in READABLE_FORMATS:
        raise PolicyError(f"{meta_path}: policy format {meta.get('format')!r}; this version reads formats "
                          f"{', '.join(map(str, READABLE_FORMATS))}")
    verified = meta["format"] >= 2
    if verified and files.record_hash({k: v for k, v in meta.items() if k != "meta_hash"}) != meta.get("meta_hash"):
        raise PolicyError(f"{meta_path} was changed after it was exported (it does not match the hash recorded "
                          f"with it); {REMEDY}")
    for name, kind in META_FIELDS.items():
        if not isinstance(meta.get(name), kind) or isinstance(meta.get(name), bool):
            raise PolicyError(f"{meta_path}: {name} is {meta.get(name)!r}, not a {kind.__name__}; {REMEDY}")
    if meta["actor"] not in ACTOR_KINDS.values():
        raise PolicyError(f"{meta_path}: unknown actor {meta['actor']!r}; known: {sorted(set(ACTOR_KINDS.values()))}")
    try:
        with open(params_path, "rb") as f:
            params = serialization.msgpack_restore(f.read())
    except OSError as error:
        raise PolicyError(f"{params_path}: cannot be read ({error.strerror}); {REMEDY}") from None
    except Exception as error:  # msgpack's own error types: cut off, garbage
        raise PolicyError(f"{params_path}: not a policy's parameters, cut off or garbage "
                          f"({type(error).__name__}: {error}); {REMEDY}") from None
    seeds = tuple(int(s) for s in meta["seeds"])
    if not isinstance(params, dict) or sorted(params) != sorted(meta["actors"]):
        raise PolicyError(f"{params_path}: holds {sorted(params) if isinstance(params, dict) else type(params).__name__}, "
                          f"{META_FILE} lists the actors {meta['actors']}; {REMEDY}")
    if verified:
        flat, hashes = _flat(params), meta.get("hashes") or {}
        if sorted(flat) != sorted(hashes):
            raise PolicyError(f"{params_path}: holds the arrays {sorted(flat)}, {META_FILE} records "
                              f"{sorted(hashes)}; {REMEDY}")
        for name, x in flat.items():
            if files.array_hash(x) != hashes[name]:
                raise PolicyError(f"{params_path}: array {name} does not match the hash recorded when it was "
                                  f"exported (the file changed on disk); {REMEDY}")
    _check_shapes(meta, params, params_path, len(seeds))
    check_run(meta, directory)
    return Policy(task=meta["task"], algo=meta["algo"], seeds=seeds, step=int(meta["step"]),
                  obs_size=int(meta["obs_size"]), action_size=int(meta["action_size"]), meta=meta, params=params,
                  verified=verified)


def _check_shapes(meta: dict, params: dict, params_path: str, num_seeds: int) -> None:
    """PolicyError unless every actor's arrays are [seeds, ...] of the shapes the record's actor has."""
    import jax

    try:
        module = actor_module(meta)
        want = jax.eval_shape(module.init, jax.random.PRNGKey(0), jax.ShapeDtypeStruct((meta["obs_size"],), np.float32))
    except Exception as error:  # a record naming sizes no actor can have
        raise PolicyError(f"{params_path}: no {meta['actor']} has the sizes its {META_FILE} records "
                          f"({type(error).__name__}: {error}); {REMEDY}") from None
    want = {name: (num_seeds, *x.shape) for name, x in _flat(want).items()}
    for which, tree in params.items():
        got = {name: tuple(np.shape(x)) for name, x in _flat(tree).items()}
        if got != want:
            differ = sorted(set(got) ^ set(want)) or [f"{n}: {got[n]} (file) vs {want[n]} (actor)" for n in sorted(got)
                                                      if got[n] != want[n]]
            raise PolicyError(f"{params_path}: the {which} actor's arrays do not fit a {meta['actor']} of hidden sizes "
                              f"{meta['hidden_sizes']} for {num_seeds} seeds of obs {meta['obs_size']} and action "
                              f"{meta['action_size']} ({'; '.join(map(str, differ[:3]))}); {REMEDY}")


def check_run(meta: dict, directory: str) -> None:
    """PolicyError if the policy sits in a run directory (its parent holds config.json) of another
    task, algorithm or seeds: a policy/ copied in from another run."""
    run_dir = os.path.dirname(os.path.abspath(directory))
    config_path = os.path.join(run_dir, "config.json")
    if os.path.basename(os.path.abspath(directory)) != POLICY_DIR or not os.path.isfile(config_path):
        return
    config = files.read_config(config_path, "restore the run's config.json (summary.json's \"config\" holds a copy)")
    from boxd_mjx.training.config import parse_seeds

    run = {"task": config.task, "algo": config.algo, "seeds": list(parse_seeds(config.seeds))}
    own = {"task": meta["task"], "algo": meta["algo"], "seeds": [int(s) for s in meta["seeds"]]}
    differ = [f"{k}: {own[k]!r} (policy) vs {run[k]!r} (run)" for k in run if own[k] != run[k]]
    if differ:
        raise PolicyError(f"{directory} is not the policy of the run in {run_dir}: " + "; ".join(differ)
                          + ". It was copied from another run; export this run's own (resume it) or play the other "
                            "run's directory")


def latest_step(path: str) -> Optional[int]:
    """The step of the policy saved in `path` (a run or policy directory), or None if there is none."""
    try:
        step = files.read_json(os.path.join(policy_dir(path), META_FILE), REMEDY).get("step")
    except files.RunFileError:
        return None
    return step if isinstance(step, int) else None
