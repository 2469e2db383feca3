"""Test-session set-up: a persistent JAX compilation cache, headless dm_control, shared env handles,
one shared short training run.

CPU compilation of an MJX step takes tens of seconds, so everything compiled is cached on disk at
~/.cache/boxd-mjx/jax or $JAX_COMPILATION_CACHE_DIR (second runs skip XLA), the env tests share
one set of jitted functions per (task, solver) through the `env_handle` fixture, and the tests that
read a real run's outputs share the one `cartpole_run`.
"""

from __future__ import annotations

import dataclasses
import functools
import os

# dm_control picks an OpenGL backend at import; the tests never render, so ask for none (this
# also silences GLFW's "DISPLAY missing" warning). A value set by the user wins.
os.environ.setdefault("MUJOCO_GL", "disabled")


# XLA:CPU without its fusion emitters for the session: compiling is most of the suite's time
# (tests/xla_codegen.py says which tests compile as train.py does instead).
import xla_codegen  # noqa: E402

xla_codegen.compile_faster()

import jax  # noqa: E402
import pytest  # noqa: E402

# $JAX_COMPILATION_CACHE_DIR, when set, names another cache (e.g. an empty one, to time a cold run).
JAX_CACHE_DIR = os.environ.get(
    "JAX_COMPILATION_CACHE_DIR", os.path.expanduser("~/.cache/boxd-mjx/jax"))
jax.config.update("jax_compilation_cache_dir", JAX_CACHE_DIR)
# Cache every executable, however quick to compile or small.
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0)
jax.config.update("jax_persistent_cache_min_entry_size_bytes", -1)

TEST_JIT_OPTIONS = xla_codegen.JIT_OPTIONS  # without LLVM optimisation (tests/xla_codegen.py)

# Batch of the wrapped env in the env tests. It is small because MJX on CPU costs about the same
# per env whatever the batch; the distribution test draws its many resets by calling this one
# compiled batched reset repeatedly, so smoke, auto-reset and distribution tests share one compile.
ENV_TEST_BATCH = 8


# The tasks whose env tests run in the default (CI) selection.
CI_TASKS = ("cartpole-balance", "point_mass-easy", "cheetah-run")


def pytest_configure(config):
    config.addinivalue_line("markers", "slow: long cases; run with BOXD_SLOW=1 / -m slow")
    config.addinivalue_line("markers", "fast_dmc_tasks(*names): the tasks a `dmc_task` test runs in the default selection")


def pytest_collection_modifyitems(items):
    # The tests that read the session's one `cartpole_run` go to one xdist worker (the `loadgroup`
    # distribution set in pyproject.toml), so the run is trained once, not per worker.
    for item in items:
        if "cartpole_run" in getattr(item, "fixturenames", ()):
            item.add_marker(pytest.mark.xdist_group("cartpole_run"))


def dmc_tasks_under_test() -> tuple[str, ...]:
    """Every ported dm_control task but the dog (`envs.HARD_TASKS`, which tests/test_envs_dog.py covers at
    sizes its minutes-long MJX compiles allow), or the comma-separated subset in $BOXD_ENV_TASKS. The
    gymnasium-robotics tasks have their own tests (tests/test_envs_maze.py)."""
    import envs

    available = envs.dm_control_tasks()
    selected = os.environ.get("BOXD_ENV_TASKS")
    if not selected:
        return tuple(name for name in available if name not in envs.HARD_TASKS)
    wanted = tuple(name.strip() for name in selected.split(",") if name.strip())
    unknown = [name for name in wanted if name not in available]
    if unknown:
        raise ValueError(f"BOXD_ENV_TASKS names {unknown}; available: {', '.join(available)}")
    return wanted


def pytest_generate_tests(metafunc):
    # Any test taking `dmc_task` runs once per task under test, so new domains are covered as soon
    # as their file exists.
    # Tasks outside CI_TASKS are marked slow: CI (-m "not slow") checks the cheap tasks and the
    # mechanism, `-m slow` checks every other domain (minutes of MJX compiles each on a 2-core CPU).
    # A test module may keep fewer tasks fast by naming them in FAST_DMC_TASKS, a test by its
    # `fast_dmc_tasks` mark.
    if "dmc_task" in metafunc.fixturenames:
        fast = getattr(metafunc.module, "FAST_DMC_TASKS", CI_TASKS)
        marked = metafunc.definition.get_closest_marker("fast_dmc_tasks")
        fast = marked.args if marked else fast
        metafunc.parametrize(
            "dmc_task",
            [
                pytest.param(name, marks=() if name in fast else pytest.mark.slow)
                for name in dmc_tasks_under_test()
            ],
        )


def test_jit(fn, **kwargs):
    return jax.jit(fn, compiler_options=TEST_JIT_OPTIONS, **kwargs)


test_jit.__test__ = False  # not a test despite the name


@dataclasses.dataclass
class EnvHandle:
    """One env and its lazily compiled functions, shared by every env test of the session."""

    name: str
    solver: str

    @functools.cached_property
    def env(self):
        import envs

        return envs.make(self.name, solver=self.solver)

    @functools.cached_property
    def step(self):
        return test_jit(self.env.step)

    @functools.cached_property
    def wrapped(self):
        import envs

        return envs.wrappers.wrap(self.env, batched=True)

    @functools.cached_property
    def wrapped_reset(self):
        return test_jit(self.wrapped.reset)

    @functools.cached_property
    def wrapped_step(self):
        return test_jit(self.wrapped.step)

    def batch_keys(self, seed: int):
        return jax.random.split(jax.random.PRNGKey(seed), ENV_TEST_BATCH)

    def initial_states(self, n: int, seed: int):
        """(n, obs_dim) reset observations and (n, nq) qpos, float64, from n independent keys."""
        import numpy as np

        calls = -(-n // ENV_TEST_BATCH)
        keys = jax.random.split(jax.random.PRNGKey(seed), calls * ENV_TEST_BATCH)
        keys = keys.reshape(calls, ENV_TEST_BATCH, -1)
        states = [self.wrapped_reset(k) for k in keys]
        obs = np.concatenate([np.asarray(s.obs, np.float64) for s in states])[:n]
        qpos = np.concatenate([np.asarray(s.pipeline_state.qpos, np.float64) for s in states])[:n]
        return obs, qpos


@functools.lru_cache(maxsize=None)
def _env_handle(name: str, solver: str) -> EnvHandle:
    return EnvHandle(name, solver)


@pytest.fixture(scope="session")
def env_handle():
    """`env_handle(name, solver="fast") -> EnvHandle`, cached for the session."""

    def get(name: str, solver: str | None = None) -> EnvHandle:
        import envs

        return _env_handle(name, solver or envs.DEFAULT_SOLVER)

    return get


# One program shape for the real-task train.py runs: cartpole-balance, BOXD-TD3, 2 seeds, small networks.
CARTPOLE_FLAGS = [
    "--task", "cartpole-balance", "--algo", "boxd-td3", "--seeds", "0-1",
    "--hidden-sizes", "32", "32", "--batch-size", "32", "--buffer-size", "5000",
    "--eval-horizon", "1000", "--no-progress",
]
# The shared run: warm-up, updates, three evaluations of 8 full-length episodes per seed (enough for
# test_evaluate's comparison with dm_control) and two kept checkpoints.
CARTPOLE_RUN_FLAGS = CARTPOLE_FLAGS + [
    "--steps", "600", "--warmup", "200", "--eval-every", "250", "--eval-episodes", "8",
    "--checkpoint-every", "250", "--keep-checkpoints", "2",
]


@pytest.fixture(scope="session")
def cartpole_run(tmp_path_factory):
    """`(run_dir, stdout)` of `python train.py CARTPOLE_RUN_FLAGS` (on the CPU: MuJoCo C on host threads),
    compiled without LLVM optimisation; trained once per session. test_trainer_e2e checks every output,
    test_evaluate plays its policy in dm_control. Tests may add files to run_dir, never change one.
    (stdout is caught with redirect_stdout, which pytest's live logging, --log-cli-level, undoes.)"""
    import contextlib
    import io

    from boxd_mjx.tools import train
    from boxd_mjx.training import program, trainer

    out = tmp_path_factory.mktemp("cartpole_run")
    stdout = io.StringIO()
    with pytest.MonkeyPatch.context() as patch, contextlib.redirect_stdout(stdout):
        patch.setattr(trainer, "make_train", functools.partial(program.make_train, compiler_options=TEST_JIT_OPTIONS))
        code = train.main(CARTPOLE_RUN_FLAGS + ["--out", str(out), "--name", "e2e"])
    assert code == 0, stdout.getvalue()[-3000:]
    return out / "e2e", stdout.getvalue()
