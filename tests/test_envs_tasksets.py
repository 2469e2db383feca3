"""A task set (tasks of one domain as one env): each row steps, resets and scores as its task alone."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs
from envs import tasksets, wrappers

EPISODE = 7  # short episodes, so the run below crosses two auto-resets


def _actions(step: int, rows: np.ndarray, action_size: int) -> jax.Array:
    return jnp.sin(jnp.arange(action_size, dtype=jnp.float32)[None] * (step + 1) + jnp.asarray(rows)[:, None])


def _rollout(env, state, rows, steps=16):
    step = jax.jit(env.step)
    out = []
    for i in range(steps):
        state = step(state, _actions(i, rows, env.action_size))
        out.append(jax.tree.map(np.asarray, (state.obs, state.reward, state.done, state.info["truncation"])))
    return out


def test_each_row_of_a_task_set_is_its_task_alone_bitwise():
    names = ("hopper-stand", "hopper-hop")
    task_set = envs.make_task_set(names, backend="mujoco")
    assert task_set.tasks == names and task_set.observation_size == 15 and task_set.action_size == 4
    rows = np.arange(4)
    tasks = jnp.asarray(rows % 2, jnp.int32)
    keys = jax.random.split(jax.random.PRNGKey(0), rows.size)
    packed_env = wrappers.wrap(task_set, episode_length=EPISODE, batched=True)
    packed = _rollout(packed_env, jax.jit(packed_env.reset_task)(keys, tasks), rows)
    rewards_differ = False
    for index, name in enumerate(names):
        mine = rows[np.asarray(tasks) == index]
        alone_env = wrappers.wrap(envs.make(name, backend="mujoco"), episode_length=EPISODE, batched=True)
        alone = _rollout(alone_env, jax.jit(alone_env.reset)(keys[mine]), mine)
        for step, (a, p) in enumerate(zip(alone, packed)):
            for what, x, y in zip(("obs", "reward", "done", "truncation"), a, p):
                np.testing.assert_array_equal(x, y[mine], err_msg=f"{name}, {what} at step {step}")
        rewards_differ |= any(np.any(p[1][mine] != p[1][rows[np.asarray(tasks) != index]]) for p in packed)
    assert rewards_differ  # the two tasks were really scored differently


def test_the_task_is_kept_over_auto_resets():
    task_set = envs.make_task_set(("hopper-stand", "hopper-hop"), backend="mujoco")
    env = wrappers.wrap(task_set, episode_length=2, batched=True)
    state = env.reset_task(jax.random.split(jax.random.PRNGKey(1), 3), jnp.asarray([1, 0, 1], jnp.int32))
    for _ in range(5):
        state = env.step(state, jnp.zeros((3, 4)))
    np.testing.assert_array_equal(state.info[tasksets.TASK_KEY], [1, 0, 1])


def test_only_tasks_of_one_physics_model_share_a_set():
    with pytest.raises(ValueError, match="cheetah-run and hopper-hop cannot share one physics model"):
        envs.make_task_set(("cheetah-run", "hopper-hop"))
    with pytest.raises(ValueError, match="each task once"):
        envs.make_task_set(("hopper-hop", "hopper-hop"))


def test_quadruped_walk_and_run_differ_only_in_the_floors_drawn_size():
    walk, run = envs.task_class("quadruped-walk")(), envs.task_class("quadruped-run")()
    assert not np.array_equal(walk.mj_model.geom_size, run.mj_model.geom_size)  # 10 m against 100 m
    assert tasksets.physics_differences(walk.mj_model, run.mj_model) == []
    hopper, walker = envs.task_class("hopper-hop")(), envs.task_class("walker-run")()
    assert tasksets.physics_differences(hopper.mj_model, walker.mj_model)


class _RaisedHop(envs.task_class("hopper-hop")):
    """hopper-hop with an episode start of its own: the torso half a metre higher."""

    TASK = "raised_hop"

    def _initialize_episode(self, key, data, model):
        data, info = super()._initialize_episode(key, data, model)
        return data.replace(qpos=data.qpos.at[1].add(0.5)), info


def test_an_episode_start_shared_by_tasks_is_traced_once():
    # hopper-stand and hopper-hop start episodes alike (one computation): the set traces it once. A
    # task with a start of its own keeps it, and each row starts as its task does alone.
    physics = envs.registry.BACKENDS["mujoco"]
    stand, hop = envs.task_class("hopper-stand"), envs.task_class("hopper-hop")
    key = jax.random.PRNGKey(3)
    for classes, owners in (((stand, hop), [0, 0]), ((stand, _RaisedHop), [0, 1])):
        task_set = tasksets.TaskSet(classes, physics=physics)
        for task, cls in enumerate(classes):
            state = jax.jit(task_set.reset_task)(key, jnp.int32(task))
            alone = jax.jit(cls(physics=physics).reset)(key)
            np.testing.assert_array_equal(state.pipeline_state.qpos, alone.pipeline_state.qpos)
            np.testing.assert_array_equal(state.obs, alone.obs)
        assert task_set._start_owners(key, task_set._physics.make_data()) == owners
