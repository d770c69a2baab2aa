"""Module-level tasks for tests/workflow/test_parallel.py (worker processes import them by name)."""

import os
import time


def square_and_where(item, progress=None):
    """(item squared, the process that ran it); sleeps ``item`` milliseconds."""
    time.sleep(item / 1000.0)
    return item * item, os.getpid()


def fail_on_three(item, progress=None):
    if item == 3:
        raise ValueError(f"item {item} refused")
    time.sleep(0.02)
    return item


def slow(item, progress=None):
    """Runs about a second in steps of 10 ms, stopping at a cancel (here) or when killed."""
    for _ in range(100):
        if progress is not None:
            progress.check()
        time.sleep(0.01)
    return item
