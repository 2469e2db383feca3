"""A PointMaze policy built by hand, so its actions are known (tests/test_evaluate_maze.py,
tests/test_render.py).

A TD3 actor (one hidden ReLU layer of 4) whose weights make it the saturating controller
a = tanh(gain (goal - position) - velocity): per axis, the hidden units are relu(u) and relu(-u)
of u = gain (goal - position) - velocity, and the output is their difference. From most starts it
reaches the goal of the medium maze and stays there.
"""
import jax
import numpy as np

from boxd_mjx.training import policy

TASK = "pointmaze-medium"
HIDDEN = (4,)
OBS_SIZE, ACTION_SIZE = 8, 2  # [position, velocity, achieved goal, goal], 2 each; the force per axis


def goal_seeking_params(gain: float) -> dict:
    hidden = np.zeros((OBS_SIZE, 4), np.float32)
    for axis in (0, 1):
        u = np.zeros(OBS_SIZE, np.float32)
        u[axis], u[2 + axis], u[6 + axis] = -gain, -1.0, gain
        hidden[:, 2 * axis], hidden[:, 2 * axis + 1] = u, -u
    out = np.array([[1, 0], [-1, 0], [0, 1], [0, -1]], np.float32)
    return {"params": {"Dense_0": {"kernel": hidden, "bias": np.zeros(4, np.float32)},
                       "Dense_1": {"kernel": out, "bias": np.zeros(ACTION_SIZE, np.float32)}}}


def known_action(obs: np.ndarray, gain: float) -> np.ndarray:
    """The controller itself, in float64."""
    return np.tanh(gain * (obs[..., 6:8] - obs[..., 0:2]) - obs[..., 2:4])


def export(run_dir: str, gains: dict[int, float]) -> dict:
    """Writes run_dir/policy/ with seed s acting with gain gains[s]; returns the stacked params."""
    seeds = sorted(gains)
    stacked = jax.tree_util.tree_map(lambda *leaves: np.stack(leaves), *[goal_seeking_params(gains[s]) for s in seeds])
    policy.export(run_dir, {"task": stacked}, task=TASK, algo="td3", seeds=seeds, step=0,
                  obs_size=OBS_SIZE, action_size=ACTION_SIZE, hidden_sizes=HIDDEN)
    return stacked
