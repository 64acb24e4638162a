"""Keeping one device call in flight while the host reads the one before.

JAX dispatches asynchronously: a jitted call returns at once and the device runs it in order. A loop
that reads each call's result (`np.asarray`, `jax.device_get`, `float`) before dispatching the next
lets the device's queue run dry every call, and each restart from an empty queue cost a `1b`
training step on an H100 about 35 ms (104.7 ms a step against 70.3 with one in flight,
BENCHMARKS.md "One H100, fourth time"). `one_ahead` dispatches call n + 1 before handing out call n.
"""

from __future__ import annotations

from typing import Iterable, Iterator, TypeVar

T = TypeVar("T")


def one_ahead(calls: Iterable[T]) -> Iterator[T]:
    """The items of `calls` in order, each handed out only once the next has been made.

    `calls` is lazy (a generator whose every item dispatches a device call): when the consumer
    asks for item n, item n + 1 is dispatched first, so the device runs it while the host reads
    n. At most two items are alive at a time, so the device holds two calls' inputs, not all."""
    it = iter(calls)
    sentinel = object()
    current = next(it, sentinel)
    if current is sentinel:
        return
    for following in it:
        yield current
        current = following
    yield current
