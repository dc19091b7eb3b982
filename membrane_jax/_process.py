"""Process housekeeping for long runs that compile many programs.

Every XLA:CPU executable keeps its machine code in memory mappings of its own, and JAX
keeps every compiled program for the life of the process. A process that compiles very
many programs (a test suite; a study over many shooting configurations) can run into
the kernel's per-process mapping limit (Linux `vm.max_map_count`, 65530 by default) and
then dies inside XLA compilation (a segmentation fault, or `LLVM ERROR: Unable to
allocate section memory`), measured here. `release_if_crowded` drops JAX's compiled
programs once the count is high; they are recompiled when next needed.
"""

from __future__ import annotations

# Well below the default limit of 65530: one large fit program adds a few thousand.
MAPPINGS_HIGH = 30_000


def mapping_count() -> int:
    """Memory mappings of this process (0 where `/proc/self/maps` does not exist)."""
    try:
        with open("/proc/self/maps", "rb") as f:
            return sum(1 for _ in f)
    except OSError:  # not Linux: no such limit to watch
        return 0


def release_if_crowded(limit: int = MAPPINGS_HIGH) -> bool:
    """`jax.clear_caches()` if this process holds more than `limit` mappings; True if it did."""
    if mapping_count() <= limit:
        return False
    import jax

    jax.clear_caches()
    return True
