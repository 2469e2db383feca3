"""One-step dynamics error vs solver iteration caps (envs.parity.rollout_parity), one config per process."""
import sys, json, time
import numpy as np, jax
import envs
from envs import parity, base
name, it, ls = sys.argv[1], sys.argv[2], sys.argv[3]
seeds = [0, 1, 2]; steps = int(sys.argv[4]) if len(sys.argv) > 4 else 200
solver = "faithful" if it == "none" else base.SolverSetting(f"it{it}_ls{ls}", int(it), int(ls))
env = envs.make(name, solver=solver)
t0 = time.time()
e = parity.rollout_parity(env, name, seeds, steps, jax.jit(env.step))
row = dict(task=name, iterations=it, ls_iterations=ls, states=len(e.step_state),
           state_median=float(np.median(e.step_state)), state_p99=float(np.percentile(e.step_state, 99)),
           state_max=float(np.max(e.step_state)), obs_median=float(np.median(e.step_obs)),
           obs_max=float(np.max(e.step_obs)), reward_max=float(np.max(e.step_reward)),
           import_obs_max=float(np.max(e.obs)), import_reward_max=float(np.max(e.reward)), seconds=time.time() - t0)
print(json.dumps(row))
