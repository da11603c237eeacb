"""Spreading the seed axis over devices with ``jax.sharding``.

Seeds are independent, so a batch (S, ...) is split along its first axis over a 1-d device mesh
named ``"seeds"``; ``jit`` then runs each device's share of a vmapped computation and the numbers
do not depend on the device count. On one device these functions are the identity.

Across processes (hosts, or several processes on one host): ``initialize`` starts
``jax.distributed`` from explicit flags (coordinator, process count and id) or from a cluster's
environment (SLURM, Open MPI, ...: ``jax.distributed.initialize``'s own detection). The Monte Carlo
driver (``jaxobs montecarlo``, and each estimator row of ``jaxobs reproduce``) then gives process i
the chunks of seeds i, i+P, i+2P, ... (``process_chunks``: each chunk holds exactly the seeds it
holds in a one-process run, so every number is the same bit for bit), and ``gather_chunks``
collects the per-seed errors (S x windows x n floats) on every process with
``multihost_utils.process_allgather``; process 0 writes the results. On the CPU backend the
collectives go through gloo (``jax_cpu_collectives_implementation``); on GPU that setting is left
alone (NCCL). See docs/distributed.md for a SLURM and a multi-GPU launch.
"""

from __future__ import annotations

import importlib.util
import os

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec


def seed_mesh(devices=None) -> Mesh:
    """A 1-d mesh over ``devices`` (default: all local devices) with axis name "seeds"."""
    devices = jax.local_devices() if devices is None else devices
    return Mesh(np.asarray(devices), ("seeds",))


def shard_seeds(tree, mesh: Mesh | None = None):
    """Place every array leaf of ``tree`` with its leading (seed) axis split over ``mesh``.

    Leaves whose leading size is not a multiple of the device count stay unsharded (replicated on
    the default device), so any seed count works; with one device nothing moves.
    """
    mesh = seed_mesh() if mesh is None else mesh
    n_dev = mesh.devices.size
    if n_dev == 1:
        return tree
    sharded = NamedSharding(mesh, PartitionSpec("seeds"))

    def place(a):
        if hasattr(a, "shape") and a.ndim >= 1 and a.shape[0] % n_dev == 0:
            return jax.device_put(a, sharded)
        return a

    return jax.tree_util.tree_map(place, tree)


def seed_sharding(n_seeds: int, mesh: Mesh | None = None) -> NamedSharding | None:
    """The sharding that splits a leading seed axis of size ``n_seeds`` over ``mesh``, or None
    (one device, or a seed count that is not a multiple of the device count)."""
    mesh = seed_mesh() if mesh is None else mesh
    n_dev = mesh.devices.size
    if n_dev == 1 or n_seeds % n_dev:
        return None
    return NamedSharding(mesh, PartitionSpec("seeds"))


def device_count() -> int:
    return jax.local_device_count()


#: environment variables that say this process is one task of a multi-process job
_CLUSTER_SIZES = ("SLURM_NTASKS", "OMPI_COMM_WORLD_SIZE", "PMI_SIZE")


def cluster_detected() -> bool:
    """Whether the environment describes a multi-process job (SLURM, Open MPI, MPICH with more
    than one task) or names a JAX coordinator (JAX_COORDINATOR_ADDRESS)."""
    if os.environ.get("JAX_COORDINATOR_ADDRESS"):
        return True
    return any(int(os.environ.get(v, "1") or 1) > 1 for v in _CLUSTER_SIZES)


def _cpu_platform() -> bool:
    """Whether JAX will run on the CPU: JAX_PLATFORMS / jax_platforms name cpu first, or no GPU
    or TPU plugin is installed. Decided without starting a backend (initialize must come first)."""
    platforms = os.environ.get("JAX_PLATFORMS") or jax.config.jax_platforms or ""
    if platforms:
        return platforms.split(",")[0].strip() == "cpu"
    plugins = ("jax_cuda12_plugin", "jax_cuda13_plugin", "jax_rocm60_plugin", "libtpu")
    return not any(importlib.util.find_spec(m) for m in plugins)


def add_process_arguments(p, what: str = "the seeds") -> None:
    """The flags of ``initialize`` on an argparse parser: --coordinator, --num-processes,
    --process-id (``what``: what the processes share, for the help text)."""
    p.add_argument("--coordinator", default=None, metavar="HOST:PORT",
                   help=f"run as one of several processes (jax.distributed) sharing {what}: "
                        "the address of process 0; with --num-processes and --process-id. "
                        "Without them a cluster's environment (SLURM, Open MPI) is detected")
    p.add_argument("--num-processes", type=int, default=None, metavar="N",
                   help="number of processes (with --coordinator)")
    p.add_argument("--process-id", type=int, default=None, metavar="I",
                   help="this process's index 0..N-1 (with --coordinator); process 0 writes")


def initialize(coordinator: str | None = None, num_processes: int | None = None,
               process_id: int | None = None) -> bool:
    """Start ``jax.distributed`` before any JAX computation; True when running as several
    processes. With ``coordinator`` ("HOST:PORT"), ``num_processes`` and ``process_id`` given,
    those are used; with none given, the cluster's environment (``cluster_detected``) through
    ``jax.distributed.initialize``'s detection, or nothing at all (one process)."""
    from jaxobs._validation import JaxobsError

    given = [v is not None for v in (coordinator, num_processes, process_id)]
    if any(given) and not all(given):
        raise JaxobsError("--coordinator, --num-processes, --process-id: give all three or none "
                          f"(got coordinator={coordinator!r}, num-processes={num_processes!r}, "
                          f"process-id={process_id!r})")
    if all(given):
        if num_processes < 1 or not 0 <= process_id < num_processes:
            raise JaxobsError(f"--process-id: expected 0..{num_processes - 1} for "
                              f"--num-processes {num_processes}, got {process_id}")
        host, _, port = coordinator.rpartition(":")
        if not host or not port.isdigit():
            raise JaxobsError(f"--coordinator: expected HOST:PORT, got {coordinator!r}")
        if num_processes == 1:
            return False
    elif not cluster_detected():
        return False
    if _cpu_platform():  # CPU collectives across processes need gloo; GPUs use NCCL
        jax.config.update("jax_cpu_collectives_implementation", "gloo")
    if all(given):
        jax.distributed.initialize(coordinator, num_processes, process_id)
    else:
        jax.distributed.initialize()
    return jax.process_count() > 1


def process_chunks(n_chunks: int) -> list[int]:
    """The chunk indices this process runs: i, i+P, i+2P, ... (all of them in one process)."""
    return list(range(jax.process_index(), n_chunks, jax.process_count()))


def gather_chunks(local: list[np.ndarray], n_chunks: int, tail: tuple = (),
                  dtype=np.float64) -> np.ndarray:
    """Every process's chunk results, in chunk order, on every process.

    ``local[j]`` is the result of chunk ``process_chunks(n_chunks)[j]``: arrays (k, ...) with
    k = the chunk size (the last chunk may be shorter). Returns the concatenation over all
    chunks, (S, ...), as numpy; in one process simply ``np.concatenate(local)``. ``tail`` and
    ``dtype``: the trailing shape and dtype of the results (a process may hold no chunk).
    """
    if jax.process_count() == 1:
        return np.concatenate(local)
    from jax.experimental import multihost_utils

    procs = jax.process_count()
    size = max((a.shape[0] for a in local), default=0)
    size = int(np.max(multihost_utils.process_allgather(np.int64(size))))
    per_proc = -(-n_chunks // procs)
    buf = np.zeros((per_proc, size, *tail), dtype=dtype)
    lengths = np.zeros(per_proc, dtype=np.int64)
    for j, a in enumerate(local):
        buf[j, :a.shape[0]] = a
        lengths[j] = a.shape[0]
    all_buf = np.asarray(multihost_utils.process_allgather(buf))  # (P, per_proc, size, ...)
    all_len = np.asarray(multihost_utils.process_allgather(lengths))
    parts = [all_buf[c % procs, c // procs, :all_len[c % procs, c // procs]]
             for c in range(n_chunks)]
    return np.concatenate(parts)
