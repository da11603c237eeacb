"""Memory known before work: what a run will hold, what the machine has, and a one-line refusal.

    need = trajectory_bytes(n_seeds, n_steps + 1, n + p)        # truth x and y of every seed
    check_fits(need, "--seeds", seeds, "hold the trajectories")  # JaxobsError when it does not fit

``available_bytes()`` is the memory a new allocation can get: on the CPU backend MemAvailable of
/proc/meminfo (or ``os.sysconf``'s available pages), on an accelerator its free device memory
(``memory_stats``). The estimates count every full-size copy a run makes (``COPIES``), so they
are upper bounds of the working set, not of the process's whole resident size.
"""

from __future__ import annotations

import os

from jaxobs._validation import JaxobsError

#: full-size copies of a trajectory while it is simulated and saved: the scan's block buffers,
#: the result, and the host copy written to disk
COPIES = 3
#: bytes per float64
F64 = 8


def available_bytes() -> int:
    """Memory available for new arrays on the default device, in bytes."""
    import jax

    dev = jax.devices()[0]
    if dev.platform != "cpu":
        stats = dev.memory_stats() or {}
        if "bytes_limit" in stats:
            return int(stats["bytes_limit"] - stats.get("bytes_in_use", 0))
    try:
        with open("/proc/meminfo") as fh:
            for line in fh:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    return os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")


def trajectory_bytes(n_seeds: int, n_samples: int, width: int, copies: int = COPIES) -> int:
    """Bytes to hold ``copies`` float64 arrays (n_seeds, n_samples, width)."""
    return int(n_seeds) * int(n_samples) * int(width) * F64 * copies


def human(n_bytes: float) -> str:
    """1.2 GB, 340 MB, ... (decimal units)."""
    for unit, size in (("TB", 1e12), ("GB", 1e9), ("MB", 1e6), ("kB", 1e3)):
        if n_bytes >= size:
            return f"{n_bytes / size:.1f} {unit}"
    return f"{int(n_bytes)} B"


def check_fits(need: int, name: str, value, what: str, hint: str = "") -> None:
    """Refuse (``JaxobsError``, one line naming ``name`` = ``value``) when ``need`` bytes exceed
    the available memory."""
    have = available_bytes()
    if need > have:
        raise JaxobsError(f"{name}: {value} needs about {human(need)} of memory to {what}; "
                          f"{human(have)} available" + (f"; {hint}" if hint else ""))


#: glibc's mallopt parameters (malloc.h)
M_TRIM_THRESHOLD, M_MMAP_THRESHOLD, M_ARENA_MAX = -1, -3, -8


def keep_freed_memory(limit: int = 1 << 30) -> bool:
    """Let the C allocator reuse freed arrays of up to ``limit`` bytes instead of returning them
    to the system: True where it applies (glibc), False elsewhere (nothing changed).

    glibc serves an allocation above its mmap threshold (adaptive, at most 32 MB on 64-bit) by a
    fresh ``mmap`` and unmaps it when freed, so every run whose output is larger pays a page
    fault per 4 kB on first touch: 16k faults, about a sixth of the CPU time of the arm's EKF on
    1000 seeds x 2001 steps (its 64 MB x_hat), and nothing for a 16 MB output, whose buffer the
    adaptive threshold already recycles. This raises the mmap and trim thresholds and keeps
    every thread on the main arena (``mallopt``; a thread's own arena maps a 64 MB block afresh
    whatever the threshold: with the thresholds alone, 3 of 5 runs still faulted 15k pages), as
    ``MALLOC_MMAP_THRESHOLD_``, ``MALLOC_TRIM_THRESHOLD_`` and ``MALLOC_ARENA_MAX=1`` in the
    environment would. Call it before JAX runs anything (its threads keep the arena they
    started with). Process-wide, and the resident size then stays near its peak: opt-in, for
    loops of large runs (benchmarks, studies).
    """
    import ctypes
    import ctypes.util
    import platform

    if not 0 < limit < 1 << 31:  # mallopt takes a C int
        raise JaxobsError(f"limit: expected bytes in (0, 2**31), got {limit!r}")
    if platform.system() != "Linux" or platform.libc_ver()[0] != "glibc":
        return False
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
    except OSError:
        return False
    return bool(libc.mallopt(M_MMAP_THRESHOLD, int(limit))
                and libc.mallopt(M_TRIM_THRESHOLD, int(limit)) and libc.mallopt(M_ARENA_MAX, 1))
