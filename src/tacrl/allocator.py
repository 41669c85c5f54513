"""Keep freed memory in the process: glibc ``malloc`` settings for training loops.

Why: a training step allocates and frees the same tensors every step. With glibc's defaults a
freed block of a few hundred KiB or more goes back to the kernel (``munmap``, or a trim of
the heap's top), and the next step's block of the same size is faulted in again page by page,
each fault zeroing 4 KiB. Measured on the 2-core VM of ``benchmarks/README.md`` (torch 2.13,
one thread): a population of 32 RNN members took about 3,000 more page faults per lockstep
step than with the settings below (1.17 million against 0.27 million in a 300-step run), the
fused GRU kernel's forward pass over two weight sets ran in 270 or 780 us depending only on
where one process's allocator happened to place its buffers (the slow processes took 500
faults per call), and with the settings a 32-member population trained 4-6% (MLP) and 2-8%
(RNN) faster in three interleaved pairs. Single runs at [64, 64] allocate less and gain little.

What: :func:`keep_freed_memory` raises ``M_MMAP_THRESHOLD`` to its maximum (32 MiB: blocks
below it come from the heap and are reused), ``M_TRIM_THRESHOLD`` to 256 MiB (the heap's
free top is returned only beyond it) and ``M_TOP_PAD`` to 64 MiB (the heap grows in larger
steps), the settings behind glibc's ``MALLOC_MMAP_THRESHOLD_``, ``MALLOC_TRIM_THRESHOLD_`` and
``MALLOC_TOP_PAD_`` variables. The cost: the process keeps the peak of its heap (plus up to
256 MiB) instead of returning it between steps. Numbers are unchanged: only where memory
comes from changes.

When: :class:`tacrl.runner.Runner` calls it once per process (populations and sweep workers
build runners), unless ``TACRL_KEEP_FREED_MEMORY=0``, or any of those ``MALLOC_*`` variables is
set (the user's own choice then stands), or the C library is not glibc (then nothing happens).
"""

from __future__ import annotations

import ctypes
import ctypes.util
import functools
import os
import platform

# mallopt parameters (glibc's malloc.h)
_M_TRIM_THRESHOLD = -1
_M_TOP_PAD = -2
_M_MMAP_THRESHOLD = -3

SETTINGS = {
    "M_MMAP_THRESHOLD": (_M_MMAP_THRESHOLD, 32 * 1024 * 1024),  # glibc's maximum on 64-bit
    "M_TRIM_THRESHOLD": (_M_TRIM_THRESHOLD, 256 * 1024 * 1024),
    "M_TOP_PAD": (_M_TOP_PAD, 64 * 1024 * 1024),
}
"""mallopt parameter -> (its number, the value set)."""

_USER_VARIABLES = ("MALLOC_MMAP_THRESHOLD_", "MALLOC_TRIM_THRESHOLD_", "MALLOC_TOP_PAD_")


@functools.cache
def keep_freed_memory() -> str:
    """Apply :data:`SETTINGS` to this process's glibc ``malloc`` (once; later calls return the
    first outcome). Returns what happened: ``"applied"``, or why not (``"disabled"``,
    ``"user settings"``, ``"not glibc"``, ``"refused: M_..."``)."""
    if os.environ.get("TACRL_KEEP_FREED_MEMORY", "1") == "0":
        return "disabled"
    if any(name in os.environ for name in _USER_VARIABLES):
        return "user settings"
    if platform.system() != "Linux" or platform.libc_ver()[0] != "glibc":
        return "not glibc"
    libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
    for name, (param, value) in SETTINGS.items():
        if libc.mallopt(ctypes.c_int(param), ctypes.c_int(value)) != 1:
            return f"refused: {name}"
    return "applied"
