"""Seeds spread over devices: a 1-D device mesh, padding to a multiple of the device count, host gathers.

Every leaf of the trainer's carry that has the leading seed axis is split over the mesh axis
`"seeds"` (`NamedSharding(mesh, P("seeds"))`); the unbatched scalars (step counter, warm-up, T) are
replicated. The program bodies are the single-device ones, run under `jax.shard_map`: each device
steps, updates and evaluates its own block of seeds with the very program a one-device run of that
many seeds would compile, and no array ever crosses devices inside a chunk. (The seeds never
interact, so there is nothing to communicate; `shard_map` makes that a guarantee, where letting the
partitioner shard a plain `jit` could choose to gather a replay buffer for a batched gather.)
The per-device decisions stay per-device: the env's `lax.cond(any(done))` asks only about that
device's seeds, which changes no value (a reset writes only the done seeds).

Seed counts that the device count does not divide are padded with copies of the last seed, which
are computed and thrown away: evaluation, logs, metrics and checkpoints see only the real seeds. A
copy behaves exactly like a real seed, so it can never be the one to go non-finite first.

Checkpoints are written from host arrays with the padding removed, so they do not depend on the
device count; a restore pads and places them with the current run's shardings (`place`).

On one device the mesh has one entry and the program is the plain one (a test compares the
compiled HLO); on several hosts, after `jax.distributed.initialize()`, the mesh spans every
process's devices and host gathers go through `multihost_utils.process_allgather` (untested here).

`benchmarks/sharding_cost.py` times the trainer's sharded chunk against the plain `jax.jit(chunk_fn)`
on the same state and says whether they compile to the same instructions (`hlo_instructions`): on
one GPU, the check that the mesh costs nothing.
"""
from __future__ import annotations

import dataclasses
from typing import Any, Callable, Optional, Sequence

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

SEED_AXIS = "seeds"
SEEDS = PartitionSpec(SEED_AXIS)  # split the leading (seed) axis over the devices
REPLICATED = PartitionSpec()


class DeviceCountError(ValueError):
    """--devices asks for more devices than there are, or fewer than one."""


def available_devices() -> list:
    """Every device of the run (all processes' after jax.distributed.initialize), in mesh order."""
    return list(jax.devices())


def check_device_count(requested: Optional[int]) -> int:
    """The number of devices to use: all of them, or `requested`, which must be in [1, available].

    Asks the backend how many devices there are (that starts it, but compiles nothing)."""
    devices = available_devices()
    available = len(devices)
    where = f"{available} {devices[0].platform} device{'s' if available != 1 else ''}"
    if requested is None:
        return available
    if isinstance(requested, bool) or not isinstance(requested, int) or requested < 1 or requested > available:
        raise DeviceCountError(
            f"--devices {requested!r}: this machine has {where}; use a number from 1 to {available}, "
            f"or leave it out to use all {available}"
        )
    if jax.process_count() > 1 and requested != available:
        raise DeviceCountError(
            f"--devices {requested!r}: with {jax.process_count()} processes every device takes part; "
            f"leave --devices out (all {available})"
        )
    return requested


def padded_count(num_seeds: int, num_devices: int) -> int:
    """The smallest multiple of `num_devices` that holds `num_seeds`."""
    return -(-num_seeds // num_devices) * num_devices


@dataclasses.dataclass(frozen=True)
class SeedLayout:
    """Which device runs which seed: `seeds` (the real ones) padded to `run_seeds`, in order, split
    into equal consecutive blocks, block i on `mesh.devices[i]`."""

    mesh: Mesh
    seeds: tuple[int, ...]
    run_seeds: tuple[int, ...]  # seeds + copies of the last seed up to a multiple of the device count

    @property
    def num_devices(self) -> int:
        return int(self.mesh.devices.size)

    @property
    def seeds_per_device(self) -> int:
        return len(self.run_seeds) // self.num_devices

    @property
    def padding(self) -> int:
        return len(self.run_seeds) - len(self.seeds)

    @property
    def seed_sharding(self) -> NamedSharding:
        return NamedSharding(self.mesh, SEEDS)

    @property
    def replicated(self) -> NamedSharding:
        return NamedSharding(self.mesh, REPLICATED)

    def shardings(self, specs: Any) -> Any:
        """A tree of PartitionSpecs (a prefix of the arguments' trees) as NamedShardings of this mesh."""
        return jax.tree_util.tree_map(lambda spec: NamedSharding(self.mesh, spec), specs,
                                      is_leaf=lambda x: isinstance(x, PartitionSpec))

    def describe(self) -> str:
        devices = self.mesh.devices.ravel()
        line = (f"{len(self.seeds)} seeds on {self.num_devices} {devices[0].platform} device"
                f"{'s' if self.num_devices != 1 else ''}, {self.seeds_per_device} per device")
        if self.padding:
            line += (f" ({self.padding} padding cop{'ies' if self.padding != 1 else 'y'} of seed {self.seeds[-1]} "
                     f"computed and discarded; a multiple of {self.num_devices} seeds wastes nothing)")
        return line

    # --- the program ----------------------------------------------------------------------------
    def compile_fn(self, fn: Callable, in_specs: Any, out_specs: Any, donate_argnums=(), **jit_kwargs) -> Callable:
        """`fn`, a program over a block of seeds, run on every device's block at once and jitted with
        these shardings (the in/out shardings equal, so donated buffers are updated in place)."""
        body = jax.shard_map(fn, mesh=self.mesh, in_specs=in_specs, out_specs=out_specs, check_vma=False)
        return jax.jit(body, in_shardings=self.shardings(in_specs), out_shardings=self.shardings(out_specs),
                       donate_argnums=donate_argnums, **jit_kwargs)

    # --- host <-> devices -----------------------------------------------------------------------
    def place(self, tree: Any, specs: Any) -> Any:
        """Host arrays (run_seeds long on the seed axis) as global arrays with these shardings."""
        shardings = jax.tree_util.tree_broadcast(self.shardings(specs), tree)

        def put(x, sharding):
            x = np.asarray(x)
            return jax.make_array_from_callback(x.shape, sharding, lambda index: x[index])

        return jax.tree_util.tree_map(put, tree, shardings)

    def pad(self, tree: Any) -> Any:
        """Host arrays with the real seeds on axis 0, extended to run_seeds by copying the last one."""
        extra = self.padding

        def pad_leaf(x):
            x = np.asarray(x)
            return x if extra == 0 else np.concatenate([x, np.repeat(x[-1:], extra, axis=0)], axis=0)

        return jax.tree_util.tree_map(pad_leaf, tree)

    def trim(self, tree: Any) -> Any:
        """Host arrays (run_seeds on axis 0) with the padding dropped."""
        return jax.tree_util.tree_map(lambda x: np.asarray(x)[: len(self.seeds)], tree)


def make_layout(seeds: Sequence[int], devices: Optional[int] = None) -> SeedLayout:
    count = check_device_count(devices)
    mesh = Mesh(np.asarray(available_devices()[:count]), (SEED_AXIS,))
    seeds = tuple(int(s) for s in seeds)
    run_seeds = seeds + (seeds[-1],) * (padded_count(len(seeds), count) - len(seeds))
    return SeedLayout(mesh=mesh, seeds=seeds, run_seeds=run_seeds)


def to_host(tree: Any) -> Any:
    """Every array of `tree` as a whole host numpy array, whichever devices (or processes) hold it."""
    if jax.process_count() > 1:
        from jax.experimental import multihost_utils

        return jax.tree_util.tree_map(np.asarray, multihost_utils.process_allgather(tree, tiled=True))
    return jax.tree_util.tree_map(np.asarray, jax.device_get(tree))



# ---------------------------------------------------------------------------------------------
# Does the mesh cost anything? (benchmarks/sharding_cost.py)
# ---------------------------------------------------------------------------------------------


def hlo_instructions(hlo_text: str) -> "collections.Counter":
    """(opcode, shape) of every instruction of an HLO module's text: the program, without names,
    metadata or sharding attributes."""
    import collections
    import re

    found = re.findall(r"^\s*(?:ROOT )?%\S+ = (.+?) ([a-z][\w\-]*)\(", hlo_text, flags=re.M)
    return collections.Counter((opcode, shape) for shape, opcode in found)
