"""The safety layer's limits on every written value (runtime/_safety.py, ``Safety.limit``).

The controller rate-limits its own output around its input history; the safety layer limits what
is *written* around the last written value, a second line that binds when the two differ (an
actuator read-back that is not what was written, a resynchronisation).  The mutation run
(bench/mutation.py, mutant O2) showed no test failed when its upward rate limit was dropped.
"""

from __future__ import annotations

import math

from hypothesis import given, settings
from hypothesis import strategies as st

from pidplus.runtime._safety import Safety


def _safety(du_max: float | None = 0.5) -> Safety:
    return Safety(y_range=(0.0, 100.0), u_min=-5.0, u_max=5.0, du_max=du_max)


def test_rate_limit_both_ways_then_the_actuator_limits():
    s = _safety()
    assert s.limit(3.0, 1.0) == 1.5  # up: at most du_max
    assert s.limit(-3.0, 1.0) == 0.5  # down: at most du_max
    assert s.limit(1.2, 1.0) == 1.2  # inside: unchanged
    assert s.limit(9.0, 4.8) == 5.0  # the actuator limit wins over the rate limit
    assert s.limit(-9.0, -4.9) == -5.0


def test_without_rate_or_previous_value_only_the_actuator_limits():
    s = _safety()
    assert s.limit(3.0, 1.0, rate=False) == 3.0
    assert s.limit(3.0, None) == 3.0
    assert s.limit(30.0, None) == 5.0
    assert _safety(None).limit(4.0, -4.0) == 4.0


def test_a_non_finite_value_writes_the_previous_one_or_u_min():
    s = _safety()
    assert s.limit(math.nan, 2.0) == 2.0
    assert s.limit(math.inf, 2.0) == 2.0
    assert s.limit(math.nan, None) == -5.0


@settings(max_examples=300, deadline=None)
@given(u=st.floats(allow_nan=True, allow_infinity=True), prev=st.floats(-5.0, 5.0),
       du=st.floats(1e-3, 20.0))
def test_every_written_value_is_inside_the_limits_and_the_rate(u, prev, du):
    s = _safety(du)
    w = s.limit(u, prev)
    assert -5.0 <= w <= 5.0
    assert abs(w - prev) <= du * (1 + 1e-12)
    if math.isfinite(u) and -5.0 <= u <= 5.0 and prev - du <= u <= prev + du:
        assert w == u
