"""Spreading the seed axis over devices with ``jax.sharding``.

Seeds are independent, so a batch (S, ...) is split along its first axis over a 1-d device mesh
named ``"seeds"``; ``jit`` then runs each device's share of a vmapped computation, and
``per_device`` each device's share of a seeds-last scan (the truth simulation, the Monte Carlo
passes), with numbers that do not depend on the device count beyond the last bit. On one device
these functions are the identity. On the CPU backend ``jaxobs simulate`` and ``jaxobs
montecarlo`` give JAX one CPU device per core (``use_cpu_devices``, ``--cpu-devices``): XLA:CPU
otherwise runs these scans on one core.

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


def per_device(fn, *seed_args):
    """``fn(*seed_args)``, each local device running ``fn`` on its share of the seeds: every
    array leaf of ``seed_args`` has a leading seed axis S, and ``fn`` returns seeds-first arrays
    (S, ...). With several local devices whose count divides S this is a ``shard_map`` over
    ``seed_mesh`` (anything ``fn`` closes over is the same on every device), so the devices work
    at once; otherwise ``fn(*seed_args)`` as it is. For use inside ``jit``.

    Why not ``jit`` with sharded inputs alone: on two XLA:CPU devices (jax 0.10.2) the
    partitioner's version of the seeds-last scans (the truth simulation, the fused Monte Carlo
    pass) took 2.1-2.2x the CPU time of one device, the ``shard_map`` one about the same as one
    device (benchmarks/simulate.py docstring)."""
    mesh = seed_mesh()
    n_dev = mesh.devices.size
    sizes = {a.shape[0] for a in jax.tree_util.tree_leaves(seed_args)}
    if n_dev == 1 or len(sizes) != 1 or sizes.pop() % n_dev:
        return fn(*seed_args)
    spec = PartitionSpec("seeds")
    return jax.shard_map(fn, mesh=mesh, in_specs=(spec,) * len(seed_args), out_specs=spec,
                         check_vma=False)(*seed_args)


def add_cpu_devices_argument(p) -> None:
    """The --cpu-devices flag of ``use_cpu_devices`` on an argparse parser."""
    p.add_argument("--cpu-devices", type=int, default=None, metavar="N",
                   help="on the CPU backend, split the seeds over N JAX CPU devices, each "
                        "running its share on its own thread (default: one per core this "
                        "process may use; 1 when running as several processes). The numbers do "
                        "not depend on it beyond the last bit (as with --chunk: a batch's size "
                        "can change how XLA rounds an entry)")


def use_cpu_devices(requested: int | None, several_processes: bool = False) -> int | None:
    """Give JAX ``requested`` CPU devices (``jax_num_cpu_devices``) before its backend starts;
    returns the count set, or None where it is left alone.

    ``requested`` None: one per core of ``os.sched_getaffinity`` (1 when ``several_processes``),
    and left alone where the user chose already (``jax_num_cpu_devices`` or
    ``--xla_force_host_platform_device_count`` set), on another platform, or once JAX runs.
    Raises ``JaxobsError`` for a count below 1, or an explicit count JAX can no longer take."""
    from jaxobs._validation import JaxobsError

    if requested is not None and (isinstance(requested, bool) or requested < 1):
        raise JaxobsError(f"--cpu-devices: expected a positive integer, got {requested!r}")
    if not _cpu_platform():
        return None
    if requested is None:
        chosen = (jax.config.jax_num_cpu_devices > 0
                  or "xla_force_host_platform_device_count" in os.environ.get("XLA_FLAGS", ""))
        if chosen:
            return None
        requested = 1 if several_processes else len(os.sched_getaffinity(0))
        try:
            jax.config.update("jax_num_cpu_devices", requested)
        except RuntimeError:  # JAX already runs (e.g. main() called in a running program)
            return None
        return requested
    try:
        jax.config.update("jax_num_cpu_devices", requested)
    except RuntimeError:
        if jax.local_device_count() == requested:
            return requested
        raise JaxobsError(f"--cpu-devices: JAX already runs in this process on "
                          f"{jax.local_device_count()} device(s); {requested} must be set "
                          "before its first computation") from None
    return requested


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
