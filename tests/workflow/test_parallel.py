"""core.parallel's local processes: this process works beside the worker processes, each taking
the next item when it is free; results in the items' order, errors and cancel from either side."""

import os
import threading

import pytest
from plugin.core import parallel
from plugin.core.errors import Cancelled
from plugin.core.progress import Progress

from tests.workflow import parallel_tasks as tasks


class Recorder(Progress):
    def __init__(self, cancel_after=None):
        super().__init__()
        self.messages, self.cancel_after = [], cancel_after

    def report(self, fraction, message):
        self.messages.append((fraction, message))

    def is_canceled(self):
        return self.cancel_after is not None and self.cancel_after.is_set()


def test_results_keep_the_items_order_and_this_process_takes_its_share():
    items = [30, 1, 1, 1, 1, 1, 1, 1]       # the first is slow: the other side takes the rest
    progress = Recorder()
    out = parallel.run(tasks.square_and_where, items, parallel.Plan(workers=2), progress,
                       names=[f"item {k}" for k in range(len(items))])
    assert [v for v, _pid in out] == [k * k for k in items]
    pids = {pid for _v, pid in out}
    assert os.getpid() in pids and len(pids) == 2
    done = [m for _f, m in progress.messages if m.endswith(f"of {len(items)})")]
    assert len(done) == len(items) and progress.messages[-1][0] == pytest.approx(1.0)


def test_an_error_of_any_item_is_raised_here():
    with pytest.raises(ValueError, match="item 3 refused"):
        parallel.run(tasks.fail_on_three, list(range(8)), parallel.Plan(workers=2))


def test_cancel_stops_both_sides():
    flag = threading.Event()
    timer = threading.Timer(0.5, flag.set)
    timer.start()
    try:
        with pytest.raises(Cancelled):
            parallel.run(tasks.slow, list(range(6)), parallel.Plan(workers=2), Recorder(cancel_after=flag))
    finally:
        timer.cancel()
    assert not [t for t in threading.enumerate() if t.name == "stripcal-local-task"]
