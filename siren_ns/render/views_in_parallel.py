"""Independent CPU renders two at a time.

The pure-torch compositor's gathers, scatters and sorts use the cores only in part, so two views composited at
once in two threads finish sooner than one after the other: the fine stage's 24 views of 320×240 on 2 cores,
2.4–2.9 s → 1.7–1.8 s, and the free-space checks' 32 views of 128×96, 0.79–0.84 s → 0.57–0.61 s (three or four
threads were no faster). Each view's result is the one a sequential loop gives, bit for bit.
"""

from __future__ import annotations

import threading
from concurrent.futures import ThreadPoolExecutor
from typing import Callable, Sequence, TypeVar

import torch

VIEWS_AT_ONCE = 2
"""Views composited at the same time on a CPU."""

T = TypeVar("T")
R = TypeVar("R")


_worker = threading.local()


def map_views(fn: Callable[[T], R], items: Sequence[T], device: torch.device | str) -> list[R]:
    """[fn(x) for x in items], `VIEWS_AT_ONCE` at a time where that pays: on a CPU, with autograd off, for more
    than one item, and not already inside a worker (a map's views, each map in a worker: its views then run one
    after the other). Autograd stays sequential (its graph is built per thread; training renders one view a
    step). The workers run without autograd too: grad mode is per thread."""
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
