"""The test order (tests/schedule.py): worksteal's first shares cost about the same, and kept groups stay whole."""

from __future__ import annotations

from dataclasses import dataclass

from tests.schedule import deal, order, share_sizes


@dataclass
class FakeItem:  # what order() reads of a pytest item
    nodeid: str
    slow: bool = False
    group: str | None = None


def test_share_sizes_are_worksteals_first_distribution():
    assert share_sizes(659, 2) == [329, 330]
    assert share_sizes(10, 3) == [3, 3, 4]
    assert share_sizes(1, 2) == [0, 1]


def test_the_costliest_tests_are_dealt_between_the_workers_not_stacked_on_one():
    costs = [380.0, 229.0, 132.0, 90.0, 81.0, 77.0] + [1.0] * 20
    shares = deal(list(range(len(costs))), lambda i: costs[i], lambda i: 1, workers=2)
    assert [len(s) for s in shares] == share_sizes(len(costs), 2)
    totals = [sum(costs[i] for i in s) for s in shares]
    assert abs(totals[0] - totals[1]) <= 100  # sorted longest-first alone: 989 against 10
    for share in shares:  # each worker starts with its costliest
        assert [costs[i] for i in share] == sorted((costs[i] for i in share), reverse=True)


def test_order_keeps_a_group_in_one_share_and_prices_unknown_tests_by_their_kind():
    items = [FakeItem("a", True), FakeItem("b", True, "shared"), FakeItem("c", True, "shared"),
             FakeItem("d"), FakeItem("e"), FakeItem("new_slow", True), FakeItem("f")]
    costs = {"a": 100.0, "b": 60.0, "c": 50.0, "d": 1.0, "e": 2.0, "f": 3.0}
    ordered = order(items, costs, 2, is_slow=lambda i: i.slow, group=lambda i: i.group)
    names = [i.nodeid for i in ordered]
    assert sorted(names) == sorted(i.nodeid for i in items)
    first = set(names[:3])  # worksteal's first share of 7 on 2 workers
    assert names.index("c") == names.index("b") + 1  # together, in collection order, in one share
    assert ("b" in first) == ("c" in first)
    # the group (110) and a (100) go to different workers; the unknown slow test costs the slow median (60)
    assert ("a" in first) != ("b" in first)


def test_without_xdist_the_order_is_costliest_first():
    items = [FakeItem(str(c)) for c in (3, 9, 1, 5)]
    ordered = order(items, {i.nodeid: float(i.nodeid) for i in items}, 1, lambda i: i.slow, lambda i: None)
    assert [i.nodeid for i in ordered] == ["9", "5", "3", "1"]
