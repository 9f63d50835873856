"""STATUSTEXT repeat limiting (ads/flight/statustext.py): per text, repeats counted, none lost."""

from __future__ import annotations

import re

from hypothesis import given, settings
from hypothesis import strategies as st

from ads.flight.statustext import STATUSTEXT_CHARS, RepeatLimiter


def test_first_goes_repeats_are_held_and_summarised_per_interval():
    lim = RepeatLimiter(10.0)
    assert lim.admit("sun0 silent", 0.0) == ["sun0 silent"]
    assert lim.admit("sun0 silent", 3.0) == []
    assert lim.admit("mode sun -> eclipse at t=3.5 s", 3.5) == ["mode sun -> eclipse at t=3.5 s"]
    assert lim.admit("sun0 silent", 6.0) == []
    assert lim.due(9.9) == []
    assert lim.due(10.0) == ["sun0 silent (+2 in 10 s)"]      # a new interval starts
    assert lim.admit("sun0 silent", 12.0) == []
    assert lim.due(20.0) == ["sun0 silent (+1 in 10 s)"]
    assert lim.due(30.0) == []                                 # quiet for an interval: forgotten
    assert lim.admit("sun0 silent", 31.0) == ["sun0 silent"]
    assert lim.suppressed == 3


def test_zero_interval_sends_every_text_and_long_texts_keep_the_count():
    lim = RepeatLimiter(0.0)
    assert [lim.admit("x", t) for t in (0.0, 0.0, 0.1)] == [["x"]] * 3
    lim = RepeatLimiter(10.0)
    long = "a" * 60
    lim.admit(long, 0.0)
    lim.admit(long, 1.0)
    (s,) = lim.flush()
    assert len(s) == STATUSTEXT_CHARS and s.endswith(" (+1 in 10 s)")


@settings(max_examples=200, deadline=None)
@given(st.lists(st.tuples(st.floats(0.0, 3.0), st.sampled_from("abc")), max_size=60),
       st.sampled_from([0.5, 2.0, 10.0]))
def test_every_occurrence_is_sent_or_counted_and_a_text_goes_at_most_once_per_interval(events,
                                                                                       interval):
    lim = RepeatLimiter(interval)
    now, sent = 0.0, []
    for dt, text in events:
        now += dt
        sent += [(now, s) for s in lim.due(now) + lim.admit(text, now)]
    sent += [(now, s) for s in lim.flush()]
    for text in "abc":
        mine = [(t, s) for t, s in sent if s == text or s.startswith(text + " (+")]
        told = sum(1 if s == text else int(re.search(r"\(\+(\d+) ", s).group(1)) for _, s in mine)
        assert told == sum(1 for _, e in events if e == text)
        times = [t for t, _ in mine[:-1]]     # the final flush may come early
        assert all(b - a >= interval - 1e-9 for a, b in zip(times, times[1:]))
