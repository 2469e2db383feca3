"""`boxd-experiment --launcher ray`: each packed program a Ray task on a Ray cluster.

The task runs the program's process (`python -m boxd_mjx.tools.experiment --program SPEC`, the same
process the local launcher starts) on the node Ray chose, with the GPUs Ray gave it, its output
appended to OUT/<program>.log by the task itself. The spec, the log and the run directories live
under --out, so --out must be storage that every node of the cluster sees at the same path.
Ray is imported only here, and only when this launcher is chosen (pip install "boxd-mjx[ray]").
"""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from typing import Optional

INSTALL = 'pip install "boxd-mjx[ray]" (or pip install ray)'
STARTED = "ray: started on node "  # the task's first line in the program's log; the driver marks it running


def missing() -> Optional[str]:
    """Why the Ray launcher cannot run here, or None."""
    try:
        import ray  # noqa: F401
    except ImportError:
        return f"--launcher ray needs Ray, not installed here: {INSTALL}"
    return None


def connect(address: Optional[str]) -> bool:
    """Ray connected: this process's existing connection (a notebook's), else `ray.init(address)`,
    whose rule for None is Ray's own: $RAY_ADDRESS, else a cluster that `ray start` runs on this
    machine, else a new local one. True when this call connected (and so disconnects after)."""
    import ray

    if ray.is_initialized():
        return False
    if address == "local":  # Ray would still take $RAY_ADDRESS over it
        os.environ.pop("RAY_ADDRESS", None)
    try:
        ray.init(address=address, include_dashboard=False)  # a local cluster: no dashboard processes
    except (ConnectionError, ValueError, RuntimeError) as error:
        raise ConnectionError(f"--ray-address {address or '(default)'}: cannot connect to a Ray cluster "
                              f"({error}); start one with `ray start --head`, or leave --ray-address out "
                              "to start a local one") from None
    return True


def cluster() -> dict:
    """The cluster's address and resources, and the most CPUs and GPUs of any one node."""
    import ray

    nodes = [node for node in ray.nodes() if node.get("Alive")]
    most = lambda key: max((node["Resources"].get(key, 0.0) for node in nodes), default=0.0)
    total = ray.cluster_resources()
    return {"address": ray.get_runtime_context().gcs_address, "nodes": len(nodes),
            "cpus": total.get("CPU", 0.0), "gpus": total.get("GPU", 0.0),
            "most_cpus_on_a_node": most("CPU"), "most_gpus_on_a_node": most("GPU")}


def describe(info: dict) -> str:
    return (f"ray cluster at {info['address']}: {info['nodes']} node{'s' if info['nodes'] != 1 else ''}, "
            f"{info['cpus']:g} CPUs, {info['gpus']:g} GPUs")


def _program_preexec():
    """What the program's process runs before exec. Ray's worker blocks SIGINT in its main thread
    (its cancel interrupts the task otherwise), and a blocked signal stays blocked across exec:
    unblock it, so the program stops on SIGINT as boxd-train does. And (Linux) SIGTERM when the
    task's worker dies, so a program never outlives a killed task."""
    prctl = None
    if sys.platform.startswith("linux"):
        import ctypes

        prctl = ctypes.CDLL(None).prctl  # looked up here: no dlopen between fork and exec

    def preexec() -> None:
        signal.pthread_sigmask(signal.SIG_UNBLOCK, (signal.SIGINT, signal.SIGTERM))
        if prctl is not None:
            prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG

    return preexec


def program_task(spec_path: str, log_path: str, mem_fraction: Optional[str]) -> dict:
    """The Ray task: the program's process on this node, its output appended to `log_path`. A
    cancel (KeyboardInterrupt here) passes one SIGINT on, and the program stops at its next
    checkpoint as boxd-train does; the task returns once the program has ended."""
    import ray

    from boxd_mjx.tools import experiment

    started, node = time.time(), ray.util.get_node_ip_address()
    env = experiment._environment(1)  # this node's package on the path; CUDA_VISIBLE_DEVICES as Ray set it
    if mem_fraction:
        env["XLA_PYTHON_CLIENT_MEM_FRACTION"] = mem_fraction
    with open(log_path, "a") as log:
        log.write(f"{STARTED}{node} (GPUs: {env.get('CUDA_VISIBLE_DEVICES') or 'none'})\n")
        log.flush()
        process = subprocess.Popen([sys.executable, "-m", "boxd_mjx.tools.experiment", "--program", spec_path],
                                   stdout=log, stderr=subprocess.STDOUT, env=env, preexec_fn=_program_preexec())
    passed_on = False
    while True:
        try:
            if process.poll() is not None:
                break
            time.sleep(0.5)
        except KeyboardInterrupt:  # ray.cancel; a repeat while the program stops is not a second stop
            if not passed_on:
                process.send_signal(signal.SIGINT)
                passed_on = True
    return {"returncode": process.returncode, "wall_s": time.time() - started, "node": node}


class RayProgram:
    """A program submitted as a Ray task: `poll` gives its return code once it has ended (-1 with
    `error` set when the task itself failed, or was cancelled before it started)."""

    def __init__(self, spec_path: str, log_path: str, name: str, cpus: float, gpus: float):
        import ray

        from boxd_mjx.tools import experiment

        package_root = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(experiment.__file__))))
        mem_fraction = f"{0.9 * gpus:.3f}" if 0 < gpus < 1 else None  # programs sharing a GPU share its memory
        task = ray.remote(program_task).options(
            name=name, num_cpus=cpus, num_gpus=gpus, max_retries=0,  # a rerun of the command resumes, not Ray
            runtime_env={"env_vars": {"PYTHONPATH": os.pathsep.join(
                p for p in (package_root, os.environ.get("PYTHONPATH")) if p)}})
        self.ref = task.remote(spec_path, log_path, mem_fraction)
        self.result: Optional[dict] = None
        self.error: Optional[str] = None
        self.cancelled = False

    def poll(self) -> Optional[int]:
        import ray

        if self.result is None and self.error is None:
            done, _ = ray.wait([self.ref], timeout=0)
            if not done:
                return None
            try:
                self.result = ray.get(self.ref)
            except ray.exceptions.TaskCancelledError:
                self.cancelled, self.error = True, "cancelled before it started"
            except ray.exceptions.RayError as error:  # a worker or node lost, the task's own exception
                self.error = f"{type(error).__name__}: {str(error).strip().splitlines()[0] if str(error).strip() else ''}"
        return self.result["returncode"] if self.result else -1

    def interrupt(self) -> None:
        import ray

        ray.cancel(self.ref)  # queued: dropped; running: a KeyboardInterrupt in the task (program_task)

    def wait(self) -> None:
        while self.poll() is None:
            time.sleep(0.2)
