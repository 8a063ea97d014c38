"""Independent CPU renders two at a time.

Part of the pure-torch compositor's work (gathers, sorts, scatters) leaves a core idle, so two views composited
at once in two threads finish sooner than one after the other: the fine stage's two maps at 12 views of
320×240 each (the demo pair, 2 cores, 6 interleaved runs), 2.1–2.6 s one view after the other, 1.9–2.2 s with
a render's views two at a time, 1.9–2.1 s with the two maps at once. Small views gain less: the free-space
checks' 16 views of 128×96 a map, 1.36 s → 1.14 s for the demo's two maps at once (median of 7), nothing for
one map's views two at a time. Each view's result is the one a sequential loop gives, bit for bit.
"""

from __future__ import annotations

import threading
from concurrent.futures import ThreadPoolExecutor
from typing import Callable, Sequence, TypeVar

import torch

VIEWS_AT_ONCE = 2
"""Views composited at the same time on a CPU."""
MIN_PIXELS = 160 * 120
"""A render's views smaller than this run one after the other: one such view is not worth a thread."""

T = TypeVar("T")
R = TypeVar("R")
_worker = threading.local()  # .busy: this thread is one of map_views' workers


def map_views(fn: Callable[[T], R], items: Sequence[T], device: torch.device | str) -> list[R]:
    """[fn(x) for x in items], `VIEWS_AT_ONCE` at a time on a CPU with autograd off, for more than one item and
    not already inside a worker (two maps, each in a worker: each map's views then run one after the other).
    Autograd stays sequential: its graph is built per thread, and training renders one view a step. The workers
    run without autograd too, since grad mode is per thread."""
    if (len(items) < 2 or torch.device(device).type != "cpu" or torch.is_grad_enabled()
            or getattr(_worker, "busy", False)):
        return [fn(x) for x in items]

    def no_grad_fn(x: T) -> R:
        _worker.busy = True
        with torch.no_grad():
            return fn(x)

    # A pool per call: threads made before a fork (a DataLoader's workers) would be missing in the child.
    with ThreadPoolExecutor(VIEWS_AT_ONCE, thread_name_prefix="siren-render") as pool:
        return list(pool.map(no_grad_fn, items))
