"""boxd-train's command line (`boxd_mjx.tools.train.main`) on the fake env of tests/trainer_fakes.py, in a
process of its own, for the tests of signals, exit codes and messages.

    python tests/cli_worker.py OUT NAME [more boxd-train flags]

Only the physics is fake (the env is built by `trainer_fakes.PointEnv`); everything else is the
command as a user runs it. Give --no-compile-cache for a compile that really runs, so a signal can
land inside it.
"""
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from boxd_mjx.training import pacing  # noqa: E402  (plain Python)

# boxd-train's main takes the signals before importing anything heavy; so does this stand-in, whose
# fakes import JAX and Brax here (main's own handlers take over what these record).
EARLY = pacing.StopSignals(waiting_for="set-up, before training starts", exit_at_once=True)

import envs  # noqa: E402
import trainer_fakes as fakes  # noqa: E402
from boxd_mjx.tools import train  # noqa: E402
from boxd_mjx.training import build  # noqa: E402

FLAGS = ["--task", "point_mass-easy", "--algo", "td3", "--seeds", "0-2", "--steps", "120", "--warmup", "40",
         "--buffer-size", "64", "--batch-size", "8", "--hidden-sizes", "8", "--eval-every", "40",
         "--eval-episodes", "2", "--episode-length", "25", "--eval-horizon", "10", "--checkpoint-every", "40",
         "--no-progress"]

_build = build.build


def fake_build(config, **kwargs):
    raw = fakes.PointEnv()
    return _build(config, env=envs.wrappers.wrap(raw, episode_length=config.episode_length, batched=True),
                  eval_env=raw, **kwargs)


if __name__ == "__main__":
    build.build = fake_build
    out, name, *more = sys.argv[1:]
    resume = "--resume" in more
    argv = more if resume else [*FLAGS, "--out", out, "--name", name, *more]
    sys.exit(train.main(argv))
