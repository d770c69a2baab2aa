"""The inputs' checksums of the report's provenance: hashlib's, hashed on threads, with
progress that moves and a cancel that stops them."""

import hashlib
import os

import pytest

from plugin.core.errors import Cancelled
from plugin.core.progress import Progress
from plugin.workflow import inputs


def test_checksums_of_the_inputs_are_hashlibs_with_progress_and_cancel(tmp_path, monkeypatch):
    monkeypatch.setattr(inputs, "HASH_BLOCK", 1000)          # many blocks a file
    sizes = {"a.las": 10_500, "b.las": 0, "c.out": 3_001}
    for name, n in sizes.items():
        (tmp_path / name).write_bytes(os.urandom(n))
    paths = [str(tmp_path / n) for n in sizes] + [str(tmp_path / "missing.las")]
    seen = []

    class Rec(Progress):
        def report(self, fraction, message):
            seen.append((fraction, message))

    got = inputs.describe_inputs(paths, Rec())
    assert [g["path"] for g in got] == [os.path.abspath(p) for p in paths[:3]]
    for g in got:
        with open(g["path"], "rb") as fh:
            data = fh.read()
        assert g["sha256"] == hashlib.sha256(data).hexdigest() and g["size"] == len(data)
    assert seen and all("checksums of the inputs" in m for _, m in seen) and max(f for f, _ in seen) <= 1.0

    class Stop(Progress):
        def is_canceled(self):
            return True

    with pytest.raises(Cancelled):
        inputs.describe_inputs(paths, Stop())
    with pytest.raises(Cancelled):
        inputs.sha256(paths[0], Stop())
