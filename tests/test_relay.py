"""agents/relay.py: the range tests answer as math.hypot does, edge values included."""

import math
import random

import pytest

from agents.relay import beyond, within

EDGES = [0.0, 1.0, -1.0, 3.0, 4.0, 5.0, 7.0, 1e-300, 5e-324, math.inf, math.nan]


def _triples():
    rng = random.Random(1)
    values = EDGES + [rng.uniform(-10.0, 10.0) for _ in range(3000)]
    for i in range(len(values) - 2):
        dx, dy, r = values[i : i + 3]
        for reach in (r, abs(r), math.hypot(dx, dy), 5.0, 0.0, math.nan):
            yield dx, dy, reach


@pytest.mark.parametrize("test, expected", [(within, "<="), (beyond, ">")])
def test_the_range_tests_give_hypots_answer(test, expected):
    """The sum of squares decides outside a 1e-9 margin, hypot inside it and on NaN: the
    same answers (3-4-5 at exactly the reach, subnormal reaches, NaN and inf)."""
    for dx, dy, reach in _triples():
        d = math.hypot(dx, dy)
        want = d <= reach if expected == "<=" else d > reach
        assert test(dx, dy, reach) is want, (dx, dy, reach)
    assert within(3.0, 4.0, 5.0) and not beyond(3.0, 4.0, 5.0)
    assert not within(math.nan, 0.0, 1.0) and not beyond(math.nan, 0.0, 1.0)
