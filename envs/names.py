"""The names the env registry knows: tasks, physics backends and solver settings.

Plain tuples that import nothing, so the command line can list and check them without loading
MuJoCo or JAX. `envs.registry` and `envs.base` build their tables from these names.
"""

# The paper's 11 DeepMind Control tasks (Section 5), in the paper's order.
TASKS: tuple[str, ...] = (
    "cheetah-run",
    "finger-turn_hard",
    "fish-swim",
    "hopper-hop",
    "hopper-stand",
    "humanoid-run",
    "humanoid-stand",
    "humanoid-walk",
    "quadruped-run",
    "quadruped-walk",
    "walker-run",
)

# Two cheap tasks that learn fast, for our own end-to-end learning tests.
TEST_TASKS: tuple[str, ...] = ("cartpole-balance", "point_mass-easy")

# The paper's hard tasks (Figure 5): DeepMind Control's dog, our largest model.
HARD_TASKS: tuple[str, ...] = ("dog-run", "dog-stand", "dog-trot", "dog-walk")

# Sparse-reward goal-reaching tasks of gymnasium-robotics, scored by success rate. The paper names
# PointMaze-Large; the medium maze is our reading of its second sparse task (envs/README.md).
SPARSE_TASKS: tuple[str, ...] = ("pointmaze-large", "pointmaze-medium")

ALL_TASKS: tuple[str, ...] = TASKS + HARD_TASKS + SPARSE_TASKS + TEST_TASKS

# Control steps per episode of each task's own time limit: DeepMind Control's 1000, and
# gymnasium-robotics' max_episode_steps for the mazes. Each env's `episode_length` equals its entry.
EPISODE_LENGTHS: dict[str, int] = {
    **{name: 1000 for name in TASKS + HARD_TASKS + TEST_TASKS},
    "pointmaze-large": 800,
    "pointmaze-medium": 600,
}

# The physics backends: MJX on the device, or MuJoCo C on host threads (envs/host.py).
BACKEND_NAMES: tuple[str, ...] = ("mjx", "mujoco")

# The constraint-solver settings (envs/base.py): fewer iterations, or dm_control's own options.
SOLVER_NAMES: tuple[str, ...] = ("fast", "faithful")
