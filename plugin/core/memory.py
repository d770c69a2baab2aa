"""Freed memory given back to the system between a command's stages."""

import sys

_libc = []


def trim():
    """glibc's malloc_trim(0): the heap's free pages go back to the system. glibc keeps freed
    arrays of up to 32 MB in its heap for reuse, so without it a long command's resident memory
    holds every earlier stage's temporaries. Returns whether it ran (False where the C library
    is not glibc)."""
    if not _libc:
        fn = None
        if sys.platform.startswith("linux"):
            try:
                import ctypes

                fn = ctypes.CDLL(None).malloc_trim
            except (OSError, AttributeError):
                fn = None
        _libc.append(fn)
    if _libc[0] is None:
        return False
    _libc[0](0)
    return True
