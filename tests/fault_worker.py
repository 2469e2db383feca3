"""A tiny training run on the fake env, in its own process, for the fault-injection test.

    python tests/fault_worker.py OUT NAME [--resume]

Prints "training from step N" when the host loop starts, and "done" at the end."""
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import jax  # noqa: E402

# The test session's persistent compilation cache (see conftest.py): every worker after the first loads
# its programs instead of compiling them.
jax.config.update("jax_compilation_cache_dir", os.path.expanduser("~/.cache/boxd-mjx/jax"))
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0)
jax.config.update("jax_persistent_cache_min_entry_size_bytes", -1)

import trainer_fakes as fakes  # noqa: E402
from boxd_mjx.training import trainer  # noqa: E402

CONFIG = dict(steps=1200, eval_every=200, checkpoint_every=200, progress_every=20, keep_checkpoints=2)


def config(out, name, resume=False):
    base = fakes.small_config(out, name=name, **CONFIG)
    return base.replace(resume=os.path.join(out, name)) if resume else base


if __name__ == "__main__":
    out, name = sys.argv[1], sys.argv[2]
    trainer.run(config(out, name, "--resume" in sys.argv), build=fakes.make_program,
                log=lambda line: print(line, flush=True))
    print("done", flush=True)
