"""Giving freed memory back to the system, where the C library can.

A service that held many runs' sample blocks (thousands of small arrays) frees them after the runs end, but
glibc keeps the freed pages in its heaps for the next allocation: the resident set stays at its peak. Its
``malloc_trim`` hands the free pages back; elsewhere (musl, macOS) this does nothing."""

from __future__ import annotations

import ctypes
import ctypes.util
from collections.abc import Callable
from functools import cache
from typing import Any


@cache
def _trim() -> Callable[[int], Any] | None:
    name = ctypes.util.find_library("c")
    if name is None:
        return None
    try:
        trim: Callable[[int], Any] = ctypes.CDLL(name).malloc_trim
    except (OSError, AttributeError):  # not glibc
        return None
    return trim


def give_back_memory() -> bool:
    """Return the C heap's free pages to the system; False where the C library cannot."""
    trim = _trim()
    if trim is None:
        return False
    trim(0)
    return True
