"""Keep freed tensor memory in the process (glibc malloc), so a training step does not page-fault
its activations back in every time.

PyTorch's CPU allocator is plain ``malloc``. glibc serves blocks above its mmap threshold with a
fresh ``mmap`` and trims freed memory at the top of the heap back to the OS above its trim
threshold. Both thresholds adapt at run time, and whether a process's multi-megabyte tensors (a
batch's float raster, the CNN's activations) are reused from the heap or mapped and page-faulted
again depends on its heap layout. Measured here (2-core machines, glibc 2.36), allocating and
freeing a 6 MB tensor in a loop: some processes re-faulted it in 5-15% of the iterations for as
long as they ran, about one fresh process in six on every iteration (the raster's ``.float() *
(1 / 255)`` then took 6-7 ms instead of 0.3-0.6). With the two thresholds fixed, the heap settles
within about 100 iterations and serves them without faults after that. With this (and the raster
scaled in place), ``bench/predictor_throughput.py`` trained MHA-JAM and MTP 17% and 19% faster
(medians of 5 and 6 runs, alternating with the code before). PyTorch's performance guide
recommends jemalloc or tcmalloc through ``LD_PRELOAD`` for the same reason; that needs a library
and an environment set before the process starts, while ``mallopt`` can be called from Python at
any time (no library does it: written by hand, with ``ctypes``).

:func:`tune_malloc` is called by the ``jam`` command line and the benchmarks. It does nothing on a
C library other than glibc, when the user chose an allocator (``LD_PRELOAD`` of jemalloc,
tcmalloc or mimalloc) or set glibc's own thresholds (``MALLOC_MMAP_THRESHOLD_``,
``MALLOC_TRIM_THRESHOLD_`` or a ``glibc.malloc`` tunable), or when ``JAM_MALLOC_TUNING=0``. The
cost: up to ``trim_threshold`` bytes of freed memory stay mapped in the process instead of going
back to the OS.
"""

from __future__ import annotations

import ctypes
import os
import platform

__all__ = ["ENV", "MMAP_THRESHOLD", "TRIM_THRESHOLD", "tune_malloc"]

#: the environment variable that turns the tuning off (``0``) or on (``1``, the default)
ENV = "JAM_MALLOC_TUNING"
#: blocks up to this size come from the heap (glibc's dynamic threshold tops out here too, 32 MiB)
MMAP_THRESHOLD = 32 << 20
#: free memory at the top of the heap is given back to the OS only above this
TRIM_THRESHOLD = 256 << 20

_M_TRIM_THRESHOLD, _M_MMAP_THRESHOLD = -1, -3  # glibc <malloc.h>
_OTHER_ALLOCATORS = ("jemalloc", "tcmalloc", "mimalloc")
_applied: tuple[str, tuple[int, int]] | None = None  # (answer, thresholds asked for)


def tune_malloc(mmap_threshold: int = MMAP_THRESHOLD, trim_threshold: int = TRIM_THRESHOLD) -> str:
    """Fix glibc's mmap and trim thresholds for this process (see the module docstring). Returns
    what happened, one of ``"tuned"``, ``"off"`` (``JAM_MALLOC_TUNING=0``), ``"user allocator"``,
    ``"user thresholds"`` or ``"not glibc"``. Decided once per process: a later call returns the
    first call's answer, and one asking for other thresholds is an error (not silently ignored)."""
    global _applied
    if _applied is not None:
        if (mmap_threshold, trim_threshold) != _applied[1]:
            raise ValueError(f"tune_malloc: this process was already tuned with mmap_threshold={_applied[1][0]}, "
                             f"trim_threshold={_applied[1][1]} ({_applied[0]}); it is decided once per process")
        return _applied[0]
    setting = os.environ.get(ENV, "1").strip()
    if setting not in ("0", "1"):
        raise ValueError(f"{ENV}={setting!r}: use 1 (tune glibc malloc's thresholds, the default) or 0 (leave them)")
    for name, value in (("mmap_threshold", mmap_threshold), ("trim_threshold", trim_threshold)):
        if not isinstance(value, int) or isinstance(value, bool) or not 0 < value <= 1 << 30:
            raise ValueError(f"tune_malloc: {name} must be an integer number of bytes in 1..2**30, got {value!r}")
    if setting == "0":
        result = "off"
    elif any(a in os.environ.get("LD_PRELOAD", "") for a in _OTHER_ALLOCATORS):
        result = "user allocator"
    elif ("MALLOC_MMAP_THRESHOLD_" in os.environ or "MALLOC_TRIM_THRESHOLD_" in os.environ
          or "glibc.malloc." in os.environ.get("GLIBC_TUNABLES", "")):
        result = "user thresholds"
    elif platform.system() != "Linux" or platform.libc_ver()[0] != "glibc":
        result = "not glibc"
    else:
        try:
            mallopt = ctypes.CDLL(None).mallopt
        except (OSError, AttributeError):
            result = "not glibc"
        else:
            mallopt.argtypes, mallopt.restype = (ctypes.c_int, ctypes.c_int), ctypes.c_int
            ok = mallopt(_M_MMAP_THRESHOLD, mmap_threshold) == 1 and mallopt(_M_TRIM_THRESHOLD, trim_threshold) == 1
            if not ok:
                raise RuntimeError(f"tune_malloc: glibc's mallopt refused mmap_threshold={mmap_threshold} or "
                                   f"trim_threshold={trim_threshold} (set {ENV}=0 to skip the tuning)")
            result = "tuned"
    _applied = (result, (mmap_threshold, trim_threshold))
    return result
