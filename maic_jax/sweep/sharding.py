"""The arm axis over every device, and several processes through ``jax.distributed``.

The arm axis of a batch of trials is sharded over every visible device: a 1-D
:class:`jax.sharding.Mesh` named ``"batch"``, the batch padded to a multiple of the device
count (padding repeats the first trial and is dropped afterwards), the shared arguments
replicated. Several hosts join through :func:`init_distributed` (``jax.distributed``); every
process builds the same global arrays from the same trial list, and process 0 alone writes
files (:func:`is_writer`).
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from typing import Any

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

PyTree = Any
BATCH = "batch"


def init_distributed(
    coordinator: str | None = None, num_processes: int | None = None, process_id: int | None = None
) -> bool:
    """Join a multi-process run through ``jax.distributed`` (returns True if joined).

    Arguments default to the environment: ``MAIC_COORDINATOR`` (host:port),
    ``MAIC_NUM_PROCESSES``, ``MAIC_PROCESS_ID``. With none set this is a no-op (one process).
    On CPU the cross-process collectives use gloo.

    Args:
        coordinator: ``host:port`` of process 0 (default ``$MAIC_COORDINATOR``).
        num_processes: the number of processes (default ``$MAIC_NUM_PROCESSES``).
        process_id: this process's index (default ``$MAIC_PROCESS_ID``).

    Returns:
        True when this process joined a multi-process run, False for a single process.
    """
    coordinator = coordinator or os.environ.get("MAIC_COORDINATOR")
    if not coordinator:
        return False
    num_processes = int(num_processes or os.environ["MAIC_NUM_PROCESSES"])
    process_id = int(process_id if process_id is not None else os.environ["MAIC_PROCESS_ID"])
    try:
        jax.config.update("jax_cpu_collectives_implementation", "gloo")
    except Exception:  # noqa: BLE001  (option renamed or gone in a later jax: default then)
        pass
    jax.distributed.initialize(coordinator, num_processes=num_processes, process_id=process_id)
    return True


def is_writer() -> bool:
    """Only process 0 writes files.

    Returns:
        True on process 0.
    """
    return jax.process_index() == 0


def device_mesh(devices: Sequence[jax.Device] | None = None) -> Mesh:
    """A 1-D mesh ``("batch",)`` over the given (default: all visible) devices.

    Args:
        devices: the devices (default: ``jax.devices()``).

    Returns:
        The Mesh.
    """
    devices = jax.devices() if devices is None else list(devices)
    return Mesh(np.asarray(devices), (BATCH,))


def padded(n: int, multiple: int) -> int:
    """The smallest multiple of ``multiple`` that is >= n.

    Args:
        n: the batch size.
        multiple: the device count.

    Returns:
        The padded size.
    """
    return -(-n // multiple) * multiple


def _global(x: np.ndarray, sharding: NamedSharding) -> jax.Array:
    x = np.asarray(x)
    return jax.make_array_from_callback(x.shape, sharding, lambda idx: x[idx])


def put_batch(tree: PyTree, mesh: Mesh, n_to: int) -> PyTree:
    """Pad every leaf's leading axis to ``n_to`` (repeating row 0) and shard it on ``batch``.

    Args:
        tree: a pytree of arrays with the arm axis first.
        mesh: the :func:`device_mesh`.
        n_to: the padded batch size (a multiple of the mesh size, >= the leaves' leading size).

    Returns:
        The pytree of global arrays, sharded on their leading axis.
    """
    sh = NamedSharding(mesh, P(BATCH))

    def put(x):
        x = np.asarray(x)
        if x.shape[0] < n_to:
            pad = np.repeat(x[:1], n_to - x.shape[0], axis=0)
            x = np.concatenate([x, pad], axis=0)
        return _global(x, sh)

    return jax.tree.map(put, tree)


def put_shared(tree: PyTree, mesh: Mesh) -> PyTree:
    """Replicate every leaf over the mesh.

    Args:
        tree: a pytree of arrays.
        mesh: the :func:`device_mesh`.

    Returns:
        The pytree of replicated global arrays.
    """
    sh = NamedSharding(mesh, P())
    return jax.tree.map(lambda x: _global(np.asarray(x), sh), tree)


def fetch(tree: PyTree) -> PyTree:
    """Global arrays -> numpy on every process.

    Args:
        tree: a pytree of (possibly sharded, multi-process) global arrays.

    Returns:
        The pytree of numpy arrays, the whole batch on every process.
    """
    if jax.process_count() > 1:
        from jax.experimental import multihost_utils

        return jax.tree.map(
            lambda x: np.asarray(multihost_utils.process_allgather(x, tiled=True)), tree
        )
    return jax.tree.map(np.asarray, jax.device_get(tree))


def broadcast(x: np.ndarray) -> np.ndarray:
    """Process 0's ``x`` on every process (``x`` itself in a single-process run).

    Args:
        x: an array (its value on process 0 counts).

    Returns:
        Process 0's ``x`` as a numpy array.
    """
    if jax.process_count() == 1:
        return x
    from jax.experimental import multihost_utils

    return np.asarray(multihost_utils.broadcast_one_to_all(x))
