"""The learner registry: every algorithm by name, with its defaults, built by `make_learner(name, **settings)`.

Names: td3, sac, redq (baselines, plain-MLP critics) and boxd-td3, boxd-sac, boxd-redq (BOXD over that
base, DroQ critics); and the paper's comparison algorithms oac, derl-td3, derl-sac, top, bro, bro-boxd
(`COMPARISONS`, settings in their block below).

Defaults have one home each. A learner's own are its module's (each base's hyperparameter class and
default config, BOXD's, OAC's and RND's constants, BRO's `BROHparams`); the registry reads them there
into `DEFAULTS`, and adds the trainer settings an algorithm fixes (`TRAINER_DEFAULTS`: the minibatch
size) and BOXD's (n, k) by preset (`preset_settings`). `algorithm_defaults` is all of them at once; the
training config takes every default it is not given from there (`boxd-train --print-config`
shows the values). A setting with a training flag has the flag's name (`boxd_n` is `--boxd-n`).

Every setting is checked here, in Python, before anything is traced or compiled: an unknown name, an
unknown setting or a value out of range raises `ValueError` naming the setting, the value and what is
allowed (`SettingError.setting` names it).

Settings:

    all      hidden_sizes; actor_hidden_sizes, critic_hidden_sizes (None: hidden_sizes); lr; actor_lr,
             critic_lr (None: lr); gamma; tau; num_critics (REDQ's: redq_critics; for BOXD, the task
             learner's)
    td3      exploration_noise, target_noise, target_noise_clip, policy_delay
    sac/redq temperature_lr (None: lr), init_temperature, target_entropy_per_action_dim
    redq     redq_critics (N), redq_subset (M)
    boxd-*   boxd_n, boxd_k, dropout, explore_actor_reduction (base | mean | max), explore_target_reduction
             (max: Eq. 7 | mean: the ablation, c = 0), boxd_fuse (True: both learners' updates as one
             vmapped base update; needs boxd_n equal to the base's critic count)

A per-run number (a learning rate, gamma, tau, a noise scale, the temperature settings, dropout) may be
given as a 1-D sequence of values instead of a number: that makes a sweep of S runs, and then *every*
hyperparameter leaf of the returned `learner.config` has a leading axis of length S, so

    jax.vmap(learner.init, in_axes=(0, None, None, 0))(keys, obs_size, action_size, learner.config)

builds one state per value (several swept settings must have the same length; they are zipped).
Shape and structure settings (sizes, counts, boxd_n, boxd_k, policy_delay, redq_subset, the reductions)
are static and cannot be swept.
"""
from __future__ import annotations

import math
from typing import Any

import jax
import numpy as np

from boxd_mjx.agents import bandit, boxd, bro, derl, oac, redq, rnd, sac, td3
from boxd_mjx.agents.names import ALL_LEARNERS, COMPARISONS, LEARNERS
from boxd_mjx.agents.types import Learner

_BASES = {"td3": td3, "sac": sac, "redq": redq}


def _shared(config: Any) -> dict[str, Any]:
    """The settings every learner has, read from its module's default config."""
    hp = config.hparams
    return {"hidden_sizes": config.actor_hidden_sizes, "actor_hidden_sizes": None, "critic_hidden_sizes": None,
            "lr": hp.actor_lr, "actor_lr": None, "critic_lr": None, "gamma": hp.gamma, "tau": hp.tau,
            "num_critics": config.num_critics}


_TD3_CONFIG, _SAC_CONFIG, _REDQ_CONFIG = td3.default_config(), sac.default_config(), redq.default_config()
_TD3 = {**_shared(_TD3_CONFIG), "policy_delay": _TD3_CONFIG.policy_delay,
        **{key: getattr(_TD3_CONFIG.hparams, key) for key in ("exploration_noise", "target_noise", "target_noise_clip")}}
_SAC = {**_shared(_SAC_CONFIG), "temperature_lr": None,
        **{key: getattr(_SAC_CONFIG.hparams, key) for key in ("init_temperature", "target_entropy_per_action_dim")}}
_REDQ = {**{k: v for k, v in _SAC.items() if k != "num_critics"}, "redq_critics": _REDQ_CONFIG.num_critics,
         "redq_subset": _REDQ_CONFIG.target_reduction.subset_size}
_BOXD = {"boxd_n": boxd.N, "boxd_k": boxd.K, "dropout": boxd.DROPOUT,
         "explore_actor_reduction": boxd.EXPLORE_ACTOR_REDUCTION,
         "explore_target_reduction": boxd.EXPLORE_TARGET_REDUCTION, "boxd_fuse": False}

DEFAULTS: dict[str, dict[str, Any]] = {
    "td3": _TD3,
    "sac": _SAC,
    "redq": _REDQ,
    "boxd-td3": {**_TD3, **_BOXD},
    "boxd-sac": {**_SAC, **_BOXD},
    "boxd-redq": {**_REDQ, **_BOXD},
}

# Settings that are pytree leaves (may be swept); all others are static.
SWEEPABLE = frozenset({
    "lr", "actor_lr", "critic_lr", "temperature_lr", "gamma", "tau", "exploration_noise", "target_noise",
    "target_noise_clip", "init_temperature", "target_entropy_per_action_dim", "dropout",
})


# --- the paper's comparison algorithms (App. C, E), on the same contract ------------------------------
#
#     oac        SAC's training; acting shifted along grad Q_UB within a KL ball: oac_beta_ub (the
#                paper's ablation: 3, 6), oac_delta; needs num_critics 2
#     bro        BroNet quantile critics (critic_width, critic_blocks; actor_width, actor_blocks),
#                num_quantiles, dual actor (kl_target, std_multiplier, init_optimism, init_regularizer,
#                adjustment_lr), pessimism, AdamW (weight_decay), bro_resets (at bro.RESET_STEPS);
#                hidden_sizes None (given: one width, repeated, for every BroNet, actors and critics, in
#                place of actor_width and critic_width; blocks kept)
#     bro-boxd   BOXD's combinator over bro: bro's settings and BOXD's boxd_n, boxd_k, dropout,
#                explore_*_reduction
#     top        bro with plain MLPs (hidden_sizes) and beta per episode from TOP's bandit over {-1, 0}
#                (bandit_lr, bandit_decay, bandit_window); top_bandit=False: beta fixed at -pessimism
#                (BRO's 0), as BRO's code, which the paper's TOP-like most likely ran
#     derl-td3,  the base's settings; the explore learner's reward adds rnd_coef (the paper tried 0.1,
#     derl-sac   1, 5) times the normalised RND bonus; rnd_lr (None: lr) trains RND's predictor
#
# TOP's bandit runs in the trainer's per-step hook `Learner.observe`, BRO's resets in its pre-update
# hook `Learner.before_update` (types.py).

_OAC = {"oac_beta_ub": oac.BETA_UB, "oac_delta": oac.DELTA}
_DERL = {"rnd_coef": rnd.RNDHparams.coef, "rnd_lr": None}
_BRO_CONFIG, _TOP_CONFIG = bro.default_config(), bro.top_config()
_BRO_LEAVES = {key: getattr(_BRO_CONFIG.hparams, key) for key in (
    "adjustment_lr", "init_optimism", "init_regularizer", "kl_target", "std_multiplier", "weight_decay")}
_BRO_SHARED = {**{k: v for k, v in _shared(_BRO_CONFIG).items() if not k.endswith("hidden_sizes")},
               "temperature_lr": None, "init_temperature": _BRO_CONFIG.hparams.init_temperature,
               "target_entropy_per_action_dim": _BRO_CONFIG.hparams.target_entropy_per_action_dim,
               "num_quantiles": _BRO_CONFIG.num_quantiles, "bro_resets": True, **_BRO_LEAVES}
_BRO = {**_BRO_SHARED, "hidden_sizes": None, "critic_width": bro.CRITIC_WIDTH, "critic_blocks": bro.CRITIC_BLOCKS,
        "actor_width": bro.ACTOR_WIDTH, "actor_blocks": bro.ACTOR_BLOCKS, "pessimism": _BRO_CONFIG.hparams.pessimism}
BRONET_LEARNERS = ("bro", "bro-boxd")  # BroNet-sized: hidden_sizes, where given, is every BroNet's width
_BRONET_WIDTHS = ("critic_width", "actor_width")
_TOP = {**_BRO_SHARED, **{k: v for k, v in _shared(_TOP_CONFIG).items() if k.endswith("hidden_sizes")},
        "top_bandit": True, "pessimism": _BRO_CONFIG.hparams.pessimism,
        "bandit_lr": bandit.LR, "bandit_decay": bandit.DECAY, "bandit_window": _TOP_CONFIG.bandit_window}
_BOXD_OVER_BRO = {k: v for k, v in _BOXD.items() if k != "boxd_fuse"}

DEFAULTS.update({
    "oac": {**_SAC, "target_entropy_per_action_dim": oac.TARGET_ENTROPY_PER_ACTION_DIM, **_OAC},
    "derl-td3": {**_TD3, **_DERL},
    "derl-sac": {**_SAC, **_DERL},
    "top": _TOP,
    "bro": _BRO,
    "bro-boxd": {**_BRO, **_BOXD_OVER_BRO},
})
SWEEPABLE = SWEEPABLE | {"oac_beta_ub", "oac_delta", "rnd_coef", "rnd_lr", "pessimism", "bandit_lr", "bandit_decay", *_BRO_LEAVES}


def _make_comparison(name: str, values: dict[str, Any]) -> Learner:
    if name == "oac":
        config = oac.default_config(_base_config("sac", sac, values))
        config = config.replace(hparams=oac.OACHparams(beta_ub=values["oac_beta_ub"], delta=values["oac_delta"]))
        return Learner(name=name, config=config, init=oac.init, update=oac.update, act=oac.act)
    if name.startswith("derl-"):
        base_name = name.removeprefix("derl-")
        rnd_hparams = rnd.RNDHparams(lr=values["lr"] if values["rnd_lr"] is None else values["rnd_lr"],
                                     coef=values["rnd_coef"])
        learner = derl.make_derl(_BASES[base_name], _base_config(base_name, _BASES[base_name], values),
                                 rnd.RNDConfig(hparams=rnd_hparams))
        return learner._replace(name=name)
    if name in ("bro", "top"):
        config = _bro_config(name, values)
        return Learner(name=name, config=config, init=bro.init, update=bro.update, act=bro.act,
                       observe=bro.observe if bro.needs_observe(config) else None,
                       before_update=bro.before_update if bro.needs_before_update(config) else None)
    if name == "bro-boxd":
        learner = boxd.make_boxd(
            bro, values["boxd_n"], values["boxd_k"], values["dropout"], values["explore_actor_reduction"],
            base_config=_bro_config(name, values), explore_target_reduction=values["explore_target_reduction"],
        )
        # BRO has no bandit to observe; its resets are the pre-update hook of both learners.
        return learner._replace(name=name, observe=None,
                                before_update=learner.before_update if values["bro_resets"] else None)
    raise AssertionError(name)  # _check_name admits only registered names


def _bro_config(name: str, values: dict[str, Any]) -> bro.BROConfig:
    lr = values["lr"]
    inherit = lambda key, fallback: fallback if values.get(key) is None else values[key]
    if name == "top":
        hidden = tuple(values["hidden_sizes"])
        config = bro.top_config().replace(
            actor_hidden_sizes=tuple(inherit("actor_hidden_sizes", hidden)),
            critic_hidden_sizes=tuple(inherit("critic_hidden_sizes", hidden)),
            bandit_window=int(values["bandit_window"]),
            bandit_arms=bandit.ARMS if values["top_bandit"] else (),  # none: beta = -pessimism, BRO's rule
        )
    else:
        config = bro.default_config().replace(
            actor_hidden_sizes=bro.bronet_sizes(int(values["actor_width"]), int(values["actor_blocks"])),
            critic_hidden_sizes=bro.bronet_sizes(int(values["critic_width"]), int(values["critic_blocks"])),
        )
    config = config.replace(num_quantiles=int(values["num_quantiles"]), num_critics=int(values["num_critics"]),
                            reset_steps=bro.RESET_STEPS if values["bro_resets"] else ())
    leaves = {key: values[key] for key in (*_BRO_LEAVES, "gamma", "tau", "init_temperature",
                                           "target_entropy_per_action_dim", "pessimism", "bandit_lr", "bandit_decay")
              if key in values}
    return config.replace(hparams=config.hparams.replace(
        actor_lr=inherit("actor_lr", lr), critic_lr=inherit("critic_lr", lr),
        temperature_lr=inherit("temperature_lr", lr), **leaves))


def _validate_comparison(name: str, values: dict[str, Any], given: dict[str, Any]) -> None:
    if name == "oac" and values["num_critics"] != 2:
        _fail(name, "num_critics", values["num_critics"], "2 (Q_UB is built from two critics)")
    if name in BRONET_LEARNERS and values["hidden_sizes"] is not None:
        sizes = values["hidden_sizes"]
        if len(set(sizes)) != 1:
            _fail(name, "hidden_sizes", sizes, (
                "one width, repeated, e.g. (64, 64): BRO's residual blocks add each block's input to its output, "
                f"so a BroNet has one width (BRO's own: critic {bro.CRITIC_WIDTH} wide with {bro.CRITIC_BLOCKS} "
                f"blocks, actor {bro.ACTOR_WIDTH} wide with {bro.ACTOR_BLOCKS} block); hidden_sizes sets the width "
                "of every actor and critic and keeps the blocks"))
        both = [key for key in _BRONET_WIDTHS if key in given]
        if both:
            _fail(name, "hidden_sizes", sizes, f"hidden_sizes or {' and '.join(both)}, not both: hidden_sizes sets "
                  f"{' and '.join(_BRONET_WIDTHS)}")
    for key in ("critic_width", "critic_blocks", "actor_width", "actor_blocks", "num_quantiles", "bandit_window"):
        if key in values:
            _check_int(name, key, values[key], 1)
    for key in ("bro_resets", "top_bandit"):
        if key in values and not isinstance(values[key], (bool, np.bool_)):
            _fail(name, key, values[key], "True or False")
    if values.get("top_bandit") and np.any(np.asarray(values["pessimism"]) != _TOP["pessimism"]):
        _fail(name, "pessimism", values["pessimism"], "the default with top_bandit=True (the bandit chooses beta)")


# The trainer settings each algorithm defaults to: its minibatch size, the paper's 256 unless its source
# fixes another. BRO's is 128 (the paper runs it with "all default hyperparameters"); the paper runs
# TOP-like at 256 "instead of 128".
_PAPER_BATCH_SIZE = 256
TRAINER_DEFAULTS: dict[str, dict[str, Any]] = {
    name: {"batch_size": 128 if name in ("bro", "bro-boxd") else _PAPER_BATCH_SIZE} for name in ALL_LEARNERS}


def default_settings(name: str) -> dict[str, Any]:
    """A copy of `name`'s default settings (what `make_learner` takes)."""
    _check_name(name)
    return dict(DEFAULTS[name])


def preset_settings(name: str, task: str, preset: str) -> dict[str, Any]:
    """BOXD's (boxd_n, boxd_k) for `task` under `preset`: the default (n, k), or with "paper" the
    paper's Table 2 (`boxd.PAPER_NK`) where it lists the task and base; {} for other algorithms."""
    _check_name(name)
    if not name.startswith("boxd-"):
        return {}
    n, k = (boxd.PAPER_NK.get((task, name.removeprefix("boxd-")), (boxd.N, boxd.K)) if preset == "paper"
            else (boxd.N, boxd.K))
    return {"boxd_n": n, "boxd_k": k}


def algorithm_defaults(name: str, task: str, preset: str = "default") -> dict[str, Any]:
    """Every default of algorithm `name` on `task`: its learner's settings, its trainer settings and,
    for BOXD, its (n, k) under `preset`. The training config fills what it is not given from here."""
    return {**default_settings(name), **TRAINER_DEFAULTS[name], **preset_settings(name, task, preset)}


def resolved_settings(name: str, **settings: Any) -> dict[str, Any]:
    """`name`'s settings as `make_learner` builds from them: its defaults under `settings`, and for
    bro and bro-boxd a given `hidden_sizes` as the width of every BroNet (actor_width, critic_width)."""
    _check_name(name)
    values = {**DEFAULTS[name], **settings}
    if name in BRONET_LEARNERS and values["hidden_sizes"] is not None:
        values.update({key: int(values["hidden_sizes"][0]) for key in _BRONET_WIDTHS})
    return values


def make_learner(name: str, **settings: Any) -> Learner:
    """The learner called `name` with `settings` over its defaults; see the module docstring."""
    _check_name(name)
    unknown = sorted(set(settings) - set(DEFAULTS[name]))
    if unknown:
        raise ValueError(
            f"{name}: unknown setting {unknown[0]!r}; valid settings are {', '.join(sorted(DEFAULTS[name]))}"
        )
    sweep_length = _validate(name, {**DEFAULTS[name], **settings}, settings)
    values = resolved_settings(name, **settings)
    # Swept values become arrays now, so a list is one leaf and not a pytree of leaves.
    values = {k: np.asarray(v, np.float32) if k in SWEEPABLE and np.ndim(v) == 1 else v for k, v in values.items()}

    if name in COMPARISONS:
        learner = _make_comparison(name, values)
        return learner._replace(config=_broadcast_leaves(learner.config, sweep_length)) if sweep_length else learner
    base_name = name.removeprefix("boxd-")
    base = _BASES[base_name]
    config = _base_config(base_name, base, values)
    if name.startswith("boxd-"):
        try:
            learner = boxd.make_boxd(
                base, values["boxd_n"], values["boxd_k"], values["dropout"], values["explore_actor_reduction"],
                base_config=config, fuse=values["boxd_fuse"], explore_target_reduction=values["explore_target_reduction"],
            )
        except ValueError as error:  # boxd_fuse with shapes that cannot stack
            raise SettingError(f"{name}: {error}", "boxd_fuse") from None
    else:
        learner = Learner(name=name, config=config, init=base.init, update=base.update, act=base.act)
    if sweep_length:
        learner = learner._replace(config=_broadcast_leaves(learner.config, sweep_length))
    return learner


# --- building configs ------------------------------------------------------------------------------


def _base_config(base_name: str, base: Any, values: dict[str, Any]) -> Any:
    hidden = tuple(values["hidden_sizes"])
    lr = values["lr"]
    inherit = lambda key, fallback: fallback if values[key] is None else values[key]
    config = base.default_config().replace(
        actor_hidden_sizes=tuple(inherit("actor_hidden_sizes", hidden)),
        critic_hidden_sizes=tuple(inherit("critic_hidden_sizes", hidden)),
        num_critics=int(values["redq_critics" if base_name == "redq" else "num_critics"]),
    )
    hparams = {
        "actor_lr": inherit("actor_lr", lr),
        "critic_lr": inherit("critic_lr", lr),
        "gamma": values["gamma"],
        "tau": values["tau"],
    }
    if base_name == "td3":
        config = config.replace(policy_delay=int(values["policy_delay"]))
        hparams.update({k: values[k] for k in ("exploration_noise", "target_noise", "target_noise_clip")})
    else:
        hparams.update({
            "temperature_lr": inherit("temperature_lr", lr),
            "init_temperature": values["init_temperature"],
            "target_entropy_per_action_dim": values["target_entropy_per_action_dim"],
        })
    if base_name == "redq":
        config = config.replace(target_reduction=redq.RandomSubsetMin(int(values["redq_subset"])))
    return config.replace(hparams=config.hparams.replace(**hparams))


def _broadcast_leaves(config: Any, length: int) -> Any:
    return jax.tree.map(lambda x: np.broadcast_to(np.asarray(x, np.float32), (length,)).copy(), config)


# --- validation ------------------------------------------------------------------------------------


class SettingError(ValueError):
    """A learner setting is invalid; `setting` is its name."""

    def __init__(self, message: str, setting: str):
        super().__init__(message)
        self.setting = setting


def _check_name(name: str) -> None:
    if name not in ALL_LEARNERS:
        raise ValueError(f"unknown learner {name!r}; choose one of {', '.join(ALL_LEARNERS)}")


def _fail(name: str, key: str, value: Any, expected: str) -> None:
    raise SettingError(f"{name}: setting {key}={value!r} is invalid; expected {expected}", key)


def _check_int(name: str, key: str, value: Any, minimum: int, maximum: int | None = None) -> None:
    ok = isinstance(value, (int, np.integer)) and not isinstance(value, bool)
    ok = ok and value >= minimum and (maximum is None or value <= maximum)
    if not ok:
        bound = f"an integer >= {minimum}" if maximum is None else f"an integer in [{minimum}, {maximum}]"
        _fail(name, key, value, bound)


def _check_sizes(name: str, key: str, value: Any) -> None:
    ok = isinstance(value, (tuple, list)) and len(value) > 0
    ok = ok and all(isinstance(v, (int, np.integer)) and not isinstance(v, bool) and v > 0 for v in value)
    if not ok:
        _fail(name, key, value, "a non-empty sequence of positive integers, e.g. (256, 256)")


# BRO's Adjustment holds its value in (e^-10, e^7.5).
_ADJUSTMENT_RANGE = (math.exp(bro.LOG_ADJUSTMENT_MIN), math.exp(bro.LOG_ADJUSTMENT_MAX), True, True,
                     f"a number in (e^{bro.LOG_ADJUSTMENT_MIN:g}, e^{bro.LOG_ADJUSTMENT_MAX:g}) = "
                     f"({math.exp(bro.LOG_ADJUSTMENT_MIN):.3g}, {math.exp(bro.LOG_ADJUSTMENT_MAX):.4g})")

_RANGES = {
    # key: (low, high, low_open, high_open, text)
    "lr": (0.0, math.inf, False, True, "a finite number >= 0"),
    "actor_lr": (0.0, math.inf, False, True, "a finite number >= 0"),
    "critic_lr": (0.0, math.inf, False, True, "a finite number >= 0"),
    "temperature_lr": (0.0, math.inf, False, True, "a finite number >= 0"),
    "gamma": (0.0, 1.0, True, False, "a number in (0, 1]"),
    "tau": (0.0, 1.0, True, False, "a number in (0, 1]"),
    "exploration_noise": (0.0, math.inf, False, True, "a finite number >= 0"),
    "target_noise": (0.0, math.inf, False, True, "a finite number >= 0"),
    "target_noise_clip": (0.0, math.inf, False, True, "a finite number >= 0"),
    "init_temperature": (0.0, math.inf, True, True, "a finite number > 0"),
    "target_entropy_per_action_dim": (-math.inf, math.inf, True, True, "a finite number"),
    "dropout": (0.0, 1.0, False, True, "a number in [0, 1)"),
    # the comparison algorithms'
    "oac_beta_ub": (0.0, math.inf, False, True, "a finite number >= 0 (the paper: 4.66; its ablation 3 and 6)"),
    "oac_delta": (0.0, math.inf, True, True, "a finite number > 0 (the paper: 23.53)"),
    "adjustment_lr": (0.0, math.inf, False, True, "a finite number >= 0"),
    "init_optimism": _ADJUSTMENT_RANGE,
    "init_regularizer": _ADJUSTMENT_RANGE,
    "pessimism": (-math.inf, math.inf, True, True, "a finite number"),
    "kl_target": (0.0, math.inf, True, True, "a finite number > 0"),
    "std_multiplier": (0.0, math.inf, True, True, "a finite number > 0"),
    "weight_decay": (0.0, math.inf, False, True, "a finite number >= 0"),
    "bandit_lr": (0.0, math.inf, False, True, "a finite number >= 0"),
    "bandit_decay": (0.0, 1.0, False, False, "a number in [0, 1]"),
    "rnd_coef": (0.0, math.inf, False, True, "a finite number >= 0 (the paper tried 0.1, 1, 5)"),
    "rnd_lr": (0.0, math.inf, False, True, "a finite number >= 0"),
}


def _as_values(name: str, key: str, value: Any) -> np.ndarray:
    """A number or a 1-D sequence of numbers as a float64 array; anything else is an error."""
    if isinstance(value, (bool, np.bool_, str)) or value is None:
        _fail(name, key, value, _RANGES[key][4] + (" (or a 1-D sequence of such numbers, to sweep)"))
    try:
        array = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        _fail(name, key, value, _RANGES[key][4] + " (or a 1-D sequence of such numbers, to sweep)")
    if array.ndim > 1 or array.size == 0 or (array.ndim == 1 and key not in SWEEPABLE):
        _fail(name, key, value, _RANGES[key][4] + " (or a non-empty 1-D sequence of such numbers, to sweep)")
    return array


def _validate(name: str, values: dict[str, Any], given: dict[str, Any]) -> int:
    """Check every setting (`given`: those the caller set); return the sweep length (0 if nothing is swept)."""
    if "hidden_sizes" in values and not (name in BRONET_LEARNERS and values["hidden_sizes"] is None):
        _check_sizes(name, "hidden_sizes", values["hidden_sizes"])
    for key in ("actor_hidden_sizes", "critic_hidden_sizes"):
        if values.get(key) is not None:
            _check_sizes(name, key, values[key])
    critics = "redq_critics" if "redq_critics" in values else "num_critics"
    _check_int(name, critics, values[critics], 1)
    if "policy_delay" in values:
        _check_int(name, "policy_delay", values["policy_delay"], 1)
    if "redq_subset" in values:
        _check_int(name, "redq_subset", values["redq_subset"], 1, values["redq_critics"])
    if "boxd_n" in values:
        _check_int(name, "boxd_n", values["boxd_n"], 1)
        _check_int(name, "boxd_k", values["boxd_k"], 1)
        if "boxd_fuse" in values and not isinstance(values["boxd_fuse"], (bool, np.bool_)):
            _fail(name, "boxd_fuse", values["boxd_fuse"], "True or False")
        if values["explore_actor_reduction"] not in boxd.EXPLORE_ACTOR_REDUCTIONS:
            _fail(name, "explore_actor_reduction", values["explore_actor_reduction"],
                  f"one of: {', '.join(boxd.EXPLORE_ACTOR_REDUCTIONS)}")
        if values["explore_target_reduction"] not in boxd.EXPLORE_TARGET_REDUCTIONS:
            _fail(name, "explore_target_reduction", values["explore_target_reduction"],
                  f"one of: {', '.join(boxd.EXPLORE_TARGET_REDUCTIONS)}")

    if name in COMPARISONS:
        _validate_comparison(name, values, given)

    lengths = {}
    for key, (low, high, low_open, high_open, text) in _RANGES.items():
        if key not in values or values[key] is None:
            continue
        array = _as_values(name, key, values[key])
        above = array > low if low_open else array >= low
        below = array < high if high_open else array <= high
        if not (np.all(np.isfinite(array)) and np.all(above) and np.all(below)):
            _fail(name, key, values[key], text)
        if array.ndim == 1:
            lengths[key] = array.shape[0]
    if len(set(lengths.values())) > 1:
        raise ValueError(f"{name}: swept settings have different lengths {lengths}; sweeps are zipped, not crossed")
    return next(iter(lengths.values()), 0)
