"""Counts of the work a stage does (images read, image pairs matched, NeRF rays rendered),
so that how a stage's cost grows with a scene can be checked by counting rather than timing.
Each process keeps its own counts; `measure()` gives what a block of code added. `elapsed`
words a long loop's progress for its log lines."""

from __future__ import annotations

import time
from collections import Counter
from contextlib import contextmanager

COUNTS: Counter = Counter()

IMAGES_READ = "images_read"
PAIRS_MATCHED = "pairs_matched"
RAYS_RENDERED = "rays_rendered"


def count(what: str, n: int = 1) -> None:
    COUNTS[what] += int(n)


@contextmanager
def measure():
    """Yields a dict that holds, once the block ends, the counts it added."""
    before = COUNTS.copy()
    out: dict[str, int] = {}
    try:
        yield out
    finally:
        out.update({k: v - before.get(k, 0) for k, v in COUNTS.items() if v != before.get(k, 0)})


def elapsed(t0: float, done: int, total: int) -> str:
    """'(E s)': the seconds since `t0` (a time.time()), and while items remain '(E s, about
    L s left)', at the rate of the `done` of `total` items that took them."""
    el = time.time() - t0
    if done <= 0 or done >= total:
        return f"({el:.0f} s)"
    return f"({el:.0f} s, about {el / done * (total - done):.0f} s left)"
