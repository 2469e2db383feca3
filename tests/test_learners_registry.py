"""The learner registry: names, defaults, sweeps, and clear errors before anything compiles."""
from __future__ import annotations

import jax
import numpy as np
import pytest

from boxd_mjx.agents import boxd, networks as nets, redq, registry
from boxd_mjx.agents.names import ALL_LEARNERS
from boxd_mjx.agents.registry import DEFAULTS, LEARNERS, default_settings, make_learner
from boxd_mjx.training import build
from boxd_mjx.training.config import ConfigError, TrainConfig


def test_all_six_names_build_with_paper_defaults():
    assert LEARNERS == ("td3", "sac", "redq", "boxd-td3", "boxd-sac", "boxd-redq")
    for name in LEARNERS:
        learner = make_learner(name)
        assert learner.name == name and learner.dual == name.startswith("boxd-")
    td3 = make_learner("td3").config
    assert td3.num_critics == 2 and td3.policy_delay == 2 and td3.actor_hidden_sizes == (256, 256)
    assert (td3.hparams.actor_lr, td3.hparams.gamma, td3.hparams.tau) == (3e-4, 0.99, 0.005)
    assert (td3.hparams.exploration_noise, td3.hparams.target_noise, td3.hparams.target_noise_clip) == (0.1, 0.2, 0.5)
    sac = make_learner("sac").config
    assert sac.hparams.init_temperature == 1.0 and sac.hparams.target_entropy_per_action_dim == -0.5
    assert sac.actor_reduction is nets.actor_min and not sac.droq
    redq_config = make_learner("redq").config
    assert redq_config.num_critics == 10 and redq_config.target_reduction == redq.RandomSubsetMin(2)
    assert redq_config.actor_reduction is nets.actor_mean


def test_boxd_configs_follow_the_spec():
    config = make_learner("boxd-redq").config
    assert config.task.droq and config.explore.droq
    assert config.task.num_critics == 10 and config.task.target_samples == 1
    assert config.task.target_reduction == redq.RandomSubsetMin(2)
    assert config.explore.num_critics == 2 and config.explore.target_samples == 2
    assert config.explore.target_reduction is boxd.target_max_of_means
    assert config.explore.actor_reduction is nets.actor_mean  # "base" for REDQ
    assert config.task.hparams.dropout_rate == config.explore.hparams.dropout_rate == 0.001
    assert make_learner("boxd-td3").config.explore.actor_reduction is nets.actor_first
    assert make_learner("boxd-sac").config.explore.actor_reduction is nets.actor_min
    assert make_learner("boxd-sac", explore_actor_reduction="max").config.explore.actor_reduction is nets.actor_max
    mean = make_learner("boxd-td3", explore_target_reduction="mean").config
    assert mean.explore.target_reduction is boxd.target_mean_of_means and mean.task.target_reduction is nets.target_min
    custom = make_learner("boxd-td3", boxd_n=10, boxd_k=4, dropout=0.01).config
    assert (custom.explore.num_critics, custom.explore.target_samples) == (10, 4)
    assert custom.task.num_critics == 2


def test_settings_override_and_inherit():
    config = make_learner("sac", hidden_sizes=[64, 32], lr=1e-3, critic_lr=5e-4).config
    assert config.actor_hidden_sizes == (64, 32) and config.critic_hidden_sizes == (64, 32)
    assert (config.hparams.actor_lr, config.hparams.critic_lr, config.hparams.temperature_lr) == (1e-3, 5e-4, 1e-3)
    config = make_learner("td3", critic_hidden_sizes=(512, 512, 512)).config
    assert config.critic_hidden_sizes == (512, 512, 512) and config.actor_hidden_sizes == (256, 256)
    hash(config.replace(hparams=None))  # static part hashable: usable as a treedef
    defaults = default_settings("boxd-td3")
    defaults["boxd_n"] = 99
    assert DEFAULTS["boxd-td3"]["boxd_n"] == 2  # a copy


def test_a_sweep_gives_every_leaf_the_same_leading_axis():
    learner = make_learner("boxd-td3", lr=[1e-4, 3e-4, 1e-3], dropout=[0.0, 0.001, 0.01])
    shapes = {np.shape(leaf) for leaf in jax.tree.leaves(learner.config)}
    assert shapes == {(3,)}
    np.testing.assert_allclose(learner.config.explore.hparams.dropout_rate, [0.0, 0.001, 0.01])
    with pytest.raises(ValueError, match="different lengths"):
        make_learner("td3", lr=[1e-4, 3e-4], tau=[0.1, 0.2, 0.3])


@pytest.mark.parametrize(
    "name, settings, words",
    [
        ("ppo", {}, ["unknown learner 'ppo'", "td3", "boxd-redq"]),
        ("boxd-td3", {"boxd_k": 0}, ["boxd_k=0", "integer >= 1"]),
        ("boxd-sac", {"boxd_n": 0}, ["boxd_n=0", "integer >= 1"]),
        ("boxd-sac", {"boxd_n": 2.5}, ["boxd_n=2.5", "integer"]),
        ("boxd-td3", {"dropout": 1.0}, ["dropout=1.0", "[0, 1)"]),
        ("boxd-td3", {"dropout": -0.1}, ["dropout=-0.1", "[0, 1)"]),
        ("td3", {"lr": -3e-4}, ["lr=-0.0003", ">= 0"]),
        ("sac", {"critic_lr": float("nan")}, ["critic_lr=nan"]),
        ("td3", {"gamma": 0.0}, ["gamma=0.0", "(0, 1]"]),
        ("td3", {"gamma": 1.5}, ["gamma=1.5", "(0, 1]"]),
        ("sac", {"tau": 0.0}, ["tau=0.0", "(0, 1]"]),
        ("sac", {"init_temperature": 0.0}, ["init_temperature=0.0", "> 0"]),
        ("td3", {"exploration_noise": -1.0}, ["exploration_noise=-1.0", ">= 0"]),
        ("td3", {"policy_delay": 0}, ["policy_delay=0", "integer >= 1"]),
        ("redq", {"redq_subset": 11}, ["redq_subset=11", "[1, 10]"]),
        ("redq", {"num_critics": 4}, ["unknown setting 'num_critics'", "redq_critics"]),
        ("td3", {"hidden_sizes": (256, 0)}, ["hidden_sizes=(256, 0)", "positive integers"]),
        ("td3", {"hidden_sizes": ()}, ["hidden_sizes=()"]),
        ("td3", {"num_critics": 0}, ["num_critics=0", "integer >= 1"]),
        ("td3", {"temperature_lr": 1e-3}, ["unknown setting 'temperature_lr'", "valid settings"]),
        ("sac", {"boxd_n": 2}, ["unknown setting 'boxd_n'"]),
        ("td3", {"learning_rate": 1e-3}, ["unknown setting 'learning_rate'"]),
        ("boxd-td3", {"explore_actor_reduction": "min"}, ["explore_actor_reduction='min'", "base", "max"]),
        ("boxd-td3", {"explore_target_reduction": "min"}, ["explore_target_reduction='min'", "max, mean"]),
        ("td3", {"gamma": "0.99"}, ["gamma='0.99'"]),
        ("td3", {"policy_delay": [1, 2]}, ["policy_delay=[1, 2]"]),
        ("td3", {"lr": [[1e-3]]}, ["lr=[[0.001]]"]),
        ("boxd-td3", {"dropout": [0.1, 1.0]}, ["dropout=[0.1, 1.0]", "[0, 1)"]),
    ],
)
def test_bad_settings_raise_a_clear_error(name, settings, words):
    with pytest.raises(ValueError) as error:
        make_learner(name, **settings)
    for word in words:
        assert word in str(error.value), (word, str(error.value))


def _kernel_widths(params) -> list[int]:
    """The output width of every Dense kernel in `params`, in order (a stacked ensemble's too)."""
    leaves = jax.tree_util.tree_flatten_with_path(params)[0]
    return [leaf.shape[-1] for path, leaf in leaves if getattr(path[-1], "key", None) == "kernel"]


@pytest.mark.parametrize("algo", ALL_LEARNERS)
def test_hidden_sizes_flag_sets_every_task_actor_and_critic(algo):
    config = build.settle(TrainConfig(task="cartpole-balance", algo=algo, hidden_sizes=(24, 24), tensorboard=False),
                           "cpu")
    assert config.hidden_sizes == (24, 24)  # what config.json records is what the networks are
    learner = build.make_learner(config)
    state = jax.eval_shape(lambda key: learner.init(key, 5, 1, learner.config), jax.random.PRNGKey(0))
    state = getattr(state, "task", state)
    actor, critic = _kernel_widths(state.actor.params), _kernel_widths(state.critic.params)
    bronet = algo in registry.BRONET_LEARNERS  # one width, BRO's blocks: actor 1 + 2 x 1, critic 1 + 2 x 2 layers
    quantiles = getattr(learner.config, "task", learner.config)
    heads = [1] if not hasattr(quantiles, "num_quantiles") else [quantiles.num_quantiles]
    assert critic == [24] * (5 if bronet else 2) + heads, critic
    hidden, head = [w for w in actor if w != 1], [w for w in actor if w == 1]  # action size 1: the heads' width
    assert hidden == [24] * (3 if bronet else 2) and actor[-len(head):] == head, actor


@pytest.mark.parametrize("algo", registry.BRONET_LEARNERS)
def test_bro_refuses_hidden_sizes_of_several_widths_before_building_anything(algo):
    with pytest.raises(ConfigError, match=r"--hidden-sizes \(64, 32\).*one width.*critic 512 wide with 2 blocks"):
        build.settle(TrainConfig(task="cartpole-balance", algo=algo, hidden_sizes=(64, 32), tensorboard=False), "cpu")
    default = build.make_learner(build.settle(TrainConfig(task="cartpole-balance", algo=algo, tensorboard=False), "cpu"))
    assert getattr(default.config, "task", default.config).critic_hidden_sizes == (512,) * 5  # BRO's own, unless given
