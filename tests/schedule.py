"""The order the tests run in: the costliest first, dealt so that each pytest-xdist worker's first share costs
about the same.

``make test`` runs pytest-xdist's worksteal scheduler, which hands each of n workers a contiguous share of the
collection up front (the first len // n tests to the first worker, and so on) and later moves tests only from
the tail of a busy worker's queue. Sorted longest-first alone, every learning run lands in the first worker's
share and runs one after another there (about 850 s on the 2-core EPYC) while the other worker runs out of work.
So the tests are dealt into n shares of those sizes, each costliest test into the share that costs least so far
(longest processing time first), each share ordered costliest first, and the shares put one after another.

The costs are CPU seconds measured by ``python benchmarks/suite_cpu.py --costs tests/cpu_seconds.json``; a test
missing from that file costs the median of its kind (slow or fast). Stale figures change only the speed.
"""

from __future__ import annotations

import json
import statistics
from collections.abc import Callable, Hashable, Sequence
from pathlib import Path
from typing import TypeVar

COSTS_FILE = Path(__file__).with_name("cpu_seconds.json")

T = TypeVar("T")


def share_sizes(count: int, workers: int) -> list[int]:
    """How many tests worksteal's first distribution gives each worker: remaining // workers left, in turn."""
    sizes = []
    for i in range(workers):
        sizes.append(count // (workers - i))
        count -= sizes[-1]
    return sizes


def deal(units: Sequence[T], cost: Callable[[T], float], size: Callable[[T], int], workers: int) -> list[list[T]]:
    """Units (a test, or tests that must stay together) dealt into ``workers`` shares, costliest first, each into
    the cheapest share that still has room for it; each share costliest first."""
    sizes = share_sizes(sum(size(u) for u in units), max(workers, 1))
    shares: list[list[T]] = [[] for _ in sizes]
    totals, counts = [0.0] * len(sizes), [0] * len(sizes)
    for unit in sorted(units, key=cost, reverse=True):
        fits = [i for i in range(len(sizes)) if counts[i] + size(unit) <= sizes[i]]
        i = min(fits or range(len(sizes)), key=lambda k: (totals[k], k))
        shares[i].append(unit)
        totals[i] += cost(unit)
        counts[i] += size(unit)
    return shares


def load_costs(path: Path = COSTS_FILE) -> dict[str, float]:
    return json.loads(path.read_text()) if path.exists() else {}


def order(items: list, costs: dict[str, float], workers: int, is_slow: Callable[[object], bool],
          group: Callable[[object], Hashable | None]) -> list:
    """``items`` (pytest items: ``nodeid``) in the order that balances ``workers`` worksteal shares. Items whose
    ``group`` is the same (not None) stay together, in their collection order, in one share."""
    known: dict[bool, list[float]] = {True: [], False: []}
    for item in items:
        if item.nodeid in costs:
            known[is_slow(item)].append(costs[item.nodeid])
    default = {kind: statistics.median(known[kind]) if known[kind] else (10.0 if kind else 1.0) for kind in known}

    def item_cost(item) -> float:
        return costs.get(item.nodeid, default[is_slow(item)])

    units: dict[Hashable, list] = {}
    for index, item in enumerate(items):
        units.setdefault(group(item) or ("item", index), []).append(item)
    shares = deal(list(units.values()), lambda u: sum(map(item_cost, u)), len, workers)
    return [item for share in shares for unit in share for item in unit]
