"""Calling a compiled Numba kernel without Numba's per-call type dispatch.

A Numba dispatcher works out the type of every argument on every call before it reaches the
compiled code: on this machine ~0.05 µs per argument warm and several times that after the
loop has slept, which for the eleven arguments of the CAN codec's calls was ~2 of the ~6 µs
a call took on the block's path.  ``bind`` does that work once and returns the compiled
entry point for exactly the types of the arguments given.

The entry point still unboxes every argument, and refuses an array of another dtype, but it
does **not** check an array's number of dimensions, memory layout or byte order.  So bind
only where every later call passes the same preallocated arrays (a Block's, a frame
layout's, a corrector's plan and scratch) and scalars of the same kinds, and keep the
dispatcher for everything else.  ``tests/test_can.py`` runs the pipeline with a ``bind``
that checks every call's types against the bound signature.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numba
from numba.core.dispatcher import Dispatcher


def signature(args: tuple[Any, ...]) -> tuple[Any, ...]:
    """Numba's types of ``args``, as its dispatcher would see them."""
    return tuple(numba.typeof(a) for a in args)


def bind(fn: Callable[..., Any], *args: Any) -> Callable[..., Any]:
    """``fn``'s compiled entry point for the types of ``args`` (loaded from Numba's cache or
    compiled now, not called).  A ``fn`` that is not a Numba dispatcher (a pure-Python
    stand-in, a test's spy) is returned as it is."""
    if not isinstance(fn, Dispatcher):
        return fn
    return fn.compile(signature(args))
