"""Scale-out over devices with JAX's own SPMD: parallel episodes split over a 1-D mesh.

Every batch of episodes (environment states, observations, recurrent states, trajectories)
carries a sharding constraint that splits its episode axis over the mesh axis ``"episodes"``;
parameters and optimiser state stay replicated. XLA's partitioner then runs each device's
episodes locally and inserts the all-reduce of the gradients (a mean over episodes) by itself.
Random numbers do not depend on the sharding (JAX's partitionable threefry), so a sharded run
reproduces the single-device run for the same seed up to the order of floating-point sums.

Single host, several devices (GPUs, or CPU devices for testing)::

    XLA_FLAGS=--xla_force_host_platform_device_count=4 python -m dpdjax.train --preset smoke --out runs/s

Several hosts: call ``jax.distributed.initialize()`` in every process before anything else;
``jax.devices()`` then lists all hosts' devices and :func:`episode_mesh` spans them.
"""

from __future__ import annotations

from typing import Optional

import jax
import numpy as np
from jax.experimental import multihost_utils
from jax.sharding import Mesh, NamedSharding, PartitionSpec

EPISODES = "episodes"


def episode_mesh(n_devices: Optional[int] = None) -> Mesh:
    """A 1-D mesh with axis ``"episodes"`` over the first ``n_devices`` devices (default all).

    Example:
      >>> mesh = episode_mesh()          # every visible device
      >>> mesh.shape["episodes"] == jax.device_count()
      True
    """
    devices = jax.devices()
    if n_devices is not None:
        if not (isinstance(n_devices, int) and 1 <= n_devices <= len(devices)):
            raise ValueError(f"n_devices: must be an integer in [1, {len(devices)}], got {n_devices!r}")
        devices = devices[:n_devices]
    return Mesh(np.array(devices), (EPISODES,))


def mesh_size(mesh: Optional[Mesh]) -> int:
    """Devices on the episode axis (1 without a mesh)."""
    return 1 if mesh is None else int(mesh.shape[EPISODES])


def shard_episodes(tree, mesh: Optional[Mesh], axis: int = 0):
    """Constrain axis ``axis`` of every leaf with more than ``axis`` dimensions to be split
    over the mesh (inside ``jit``). Leaves with fewer dimensions are left alone; without a
    mesh this is the identity."""
    if mesh is None:
        return tree
    spec = PartitionSpec(*([None] * axis + [EPISODES]))
    sharding = NamedSharding(mesh, spec)

    def one(x):
        if getattr(x, "ndim", 0) <= axis:
            return x
        return jax.lax.with_sharding_constraint(x, sharding)

    return jax.tree.map(one, tree)


def check_divisible(n: int, mesh: Optional[Mesh], field: str) -> None:
    """Raise a ValueError naming ``field`` if ``n`` episodes do not split evenly over the mesh."""
    d = mesh_size(mesh)
    if n % d:
        raise ValueError(f"{field}: {n} episodes do not split evenly over {d} devices")


def replicate(tree, mesh: Optional[Mesh]):
    """Place every leaf, whole, on every device of the mesh (parameters, optimiser state)."""
    if mesh is None:
        return tree
    return jax.device_put(tree, NamedSharding(mesh, PartitionSpec()))


def to_host(tree):
    """Fetch a pytree of (possibly sharded) arrays as NumPy. On one host this is
    ``jax.device_get``; across hosts every process receives the whole value
    (``multihost_utils.process_allgather``)."""
    if jax.process_count() == 1:
        return jax.device_get(tree)
    return multihost_utils.process_allgather(tree, tiled=True)
