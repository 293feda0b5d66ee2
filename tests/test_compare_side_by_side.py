"""The demo's two SCR trainings (the default mode and base) run at the same time, and an error in
either reaches the caller (pipeline.runner.compare._side_by_side, used by run_with_comparison).
The full demo, with its real background jobs, is tests/test_pipeline_demo.py."""
import threading

import pytest

from pipeline.runner.compare import _side_by_side


def test_the_calls_run_at_the_same_time_and_return_in_order():
    both = threading.Barrier(2, timeout=30)  # passes only when the two calls wait at once

    def call(value):
        both.wait()
        return value

    assert _side_by_side(lambda: call("own"), lambda: call(["base"])) == ["own", ["base"]]


def test_an_error_in_either_call_is_raised_after_both_have_ended():
    ended = []

    def slow_ok():
        threading.Event().wait(0.3)
        ended.append("ok")
        return 1

    def fails():
        raise RuntimeError("train job failed")

    with pytest.raises(RuntimeError, match="train job failed"):
        _side_by_side(fails, slow_ok)
    assert ended == ["ok"]  # the other training was not abandoned half-way
