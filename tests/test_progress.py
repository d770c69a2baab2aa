"""The time-left estimate and the threaded runner of core/progress.py."""

import threading

import pytest

from plugin.core.errors import Cancelled
from plugin.core.progress import Progress, TimeLeft, format_seconds, threaded


class Clock:
    def __init__(self):
        self.t = 0.0

    def __call__(self):
        return self.t


def test_time_left_follows_the_recent_rate():
    clock = Clock()
    left = TimeLeft(window_s=10.0, min_s=2.0, clock=clock)
    assert left.update(0.0) is None
    clock.t = 1.0
    assert left.update(0.1) is None                       # too early to say
    for k in range(2, 12):                                # 10 % per second
        clock.t = float(k)
        est = left.update(0.1 * k / 2 + 0.05)
    assert est == pytest.approx((1 - 0.6) / 0.05, rel=0.3)
    for k in range(12, 40):                               # then 1 % per second: the estimate follows
        clock.t = float(k)
        est = left.update(0.65 + 0.01 * (k - 11))
    assert est == pytest.approx((1 - 0.93) / 0.01, rel=0.25)
    assert format_seconds(42) == "about 40 s" and format_seconds(185) == "about 3 min"
    assert format_seconds(5000) == "about 1 h 23 min"


def test_threaded_runs_all_forwards_progress_and_cancel():
    seen = []

    class Rec(Progress):
        def report(self, fraction, message):
            seen.append(fraction)

    def job(k):
        def run(p):
            for i in range(5):
                p.update((i + 1) / 5, f"job {k}")
                p.check()
            return k * k
        return run

    rec = Rec()
    assert threaded([job(k) for k in range(5)], rec, workers=2) == [0, 1, 4, 9, 16]
    assert threaded([job(k) for k in range(3)], rec, workers=1) == [0, 1, 4]
    assert seen and max(seen) <= 1.0

    gate = threading.Event()

    class Stop(Progress):
        def is_canceled(self):
            return True

    def slow(p):
        gate.wait(5)
        p.check()
        return 1

    with pytest.raises(Cancelled):
        threaded([slow, slow], Stop(), workers=2, poll_s=0.01)
    gate.set()

    def bad(p):
        raise ValueError("no")

    with pytest.raises(ValueError):
        threaded([bad, job(1)], Rec(), workers=2)
