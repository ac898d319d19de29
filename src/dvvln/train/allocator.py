"""The process's memory allocator, as long CPU training runs need it (docs/training.md,
section 3).

Preloaded jemalloc (``LD_PRELOAD``; the ``ray`` extra ships a build) keeps a training
process's resident memory flat where glibc's heap fragments. With jemalloc's default
decay, though, freed pages go back to the OS within seconds and fault in again at the
next step: a third of the CPU time goes to the kernel, and a packed training step takes
about twice as long (measured on two CPUs, section 3). So when the process runs under
jemalloc and ``MALLOC_CONF`` says nothing of decay, ``keep_freed_pages`` turns decay
off at run time through ``mallctl``, for the arenas that exist and those made later;
the ``--max-resident-gb`` restart bounds what that keeps. A ``MALLOC_CONF`` that sets
``dirty_decay_ms`` or ``muzzy_decay_ms`` is the user's choice and is left as it is.
"""

from __future__ import annotations

import ctypes
import os
from typing import Optional

DECAY_KEYS = ("dirty_decay_ms", "muzzy_decay_ms")


def _mallctl() -> Optional[ctypes._CFuncPtr]:
    """jemalloc's ``mallctl`` when jemalloc is this process's allocator, else None."""
    try:
        function = ctypes.CDLL(None).mallctl
    except (AttributeError, OSError, TypeError):  # no jemalloc, or no dlopen(NULL) on this OS
        return None
    function.argtypes = [ctypes.c_char_p, ctypes.c_void_p, ctypes.POINTER(ctypes.c_size_t),
                         ctypes.c_void_p, ctypes.c_size_t]
    function.restype = ctypes.c_int
    return function


def _write(mallctl, name: str, value: int) -> None:
    new = ctypes.c_ssize_t(value)
    code = mallctl(name.encode(), None, None, ctypes.byref(new), ctypes.sizeof(new))
    if code:
        raise OSError(code, f"jemalloc mallctl {name!r} = {value}: {os.strerror(code)}")


def read_decay(name: str) -> Optional[int]:
    """A jemalloc ssize_t setting (``arenas.dirty_decay_ms``, ``arena.0.muzzy_decay_ms``,
    ...), or None where jemalloc is not the allocator."""
    mallctl = _mallctl()
    if mallctl is None:
        return None
    value, size = ctypes.c_ssize_t(0), ctypes.c_size_t(ctypes.sizeof(ctypes.c_ssize_t))
    code = mallctl(name.encode(), ctypes.byref(value), ctypes.byref(size), None, 0)
    if code:
        raise OSError(code, f"jemalloc mallctl {name!r}: {os.strerror(code)}")
    return value.value


def keep_freed_pages() -> str:
    """Turn jemalloc's page decay off unless ``MALLOC_CONF`` sets it; returns what the
    process's allocator now does, for the training log."""
    mallctl = _mallctl()
    if mallctl is None:
        return "not jemalloc (for long runs preload it: docs/training.md, section 3)"
    conf = os.environ.get("MALLOC_CONF", "")
    if any(key in conf for key in DECAY_KEYS):
        return f"jemalloc, MALLOC_CONF={conf!r} as given"
    narenas, size = ctypes.c_uint(0), ctypes.c_size_t(ctypes.sizeof(ctypes.c_uint))
    code = mallctl(b"arenas.narenas", ctypes.byref(narenas), ctypes.byref(size), None, 0)
    if code:
        raise OSError(code, f"jemalloc mallctl 'arenas.narenas': {os.strerror(code)}")
    for key in DECAY_KEYS:
        _write(mallctl, f"arenas.{key}", -1)  # arenas made from now on
        for arena in range(narenas.value):
            try:
                _write(mallctl, f"arena.{arena}.{key}", -1)
            except OSError:  # an index with no arena behind it (never initialised)
                continue
    return "jemalloc, freed pages kept (dirty and muzzy decay off; MALLOC_CONF can set them)"
