"""Keep freed heap memory in the process that encodes images, instead of giving it back.

libjxl's encoder allocates about 9 MB of working memory for each image it encodes (even a
16x16 one) and frees it at the end; glibc's malloc then returns the top of the heap to the
kernel (`M_TRIM_THRESHOLD`, 128 KB by default), so the next image faults the same 9 MB in
again, page by page, each page zeroed by the kernel. At 224x224 that was about half of an
image's encoding time (docs/benchmarks.md, "Export"). Raising the trim threshold (and
fixing the mmap threshold, which glibc would otherwise move) keeps those pages mapped;
the encoded bytes are the same. A no-op where the C library is not glibc.

Only for processes that exist to encode (the export's workers, the benchmark): setting
`M_MMAP_THRESHOLD` turns glibc's dynamic mmap threshold off for the rest of the process's
life, which made every later large allocation of a long-lived process (the server, a test
run) an mmap/munmap pair: torch training in the same process ran ~40 % slower. An export
with one worker runs in the calling process and keeps glibc's defaults.
"""

from __future__ import annotations

import ctypes
import ctypes.util

M_TRIM_THRESHOLD, M_MMAP_THRESHOLD = -1, -3  # glibc's malloc.h
GLIBC_DEFAULT = 128 * 1024
TRIM_BYTES = 128 << 20  # freed memory kept for reuse, at most
MMAP_BYTES = 32 << 20  # allocations below this come from the heap (glibc's largest allowed)


def _libc():
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        return libc if hasattr(libc, "mallopt") and hasattr(libc, "malloc_trim") else None
    except OSError:
        return None


def keep_freed_memory() -> None:
    """For a worker process: freed memory stays mapped, for the next image."""
    libc = _libc()
    if libc is not None:
        libc.mallopt(M_MMAP_THRESHOLD, MMAP_BYTES)
        libc.mallopt(M_TRIM_THRESHOLD, TRIM_BYTES)
