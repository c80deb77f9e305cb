"""The shared process lifecycle (proto/lifecycle.py)."""
from __future__ import annotations

import gc
import logging
import threading

from clearance.proto.lifecycle import Lifecycle


class _Proc(Lifecycle):
    _log = logging.getLogger("test")

    def __init__(self, fail: bool = False) -> None:
        self.should_exit = threading.Event()
        self.fail = fail
        self.frozen_while_serving = None
        self.shut = 0

    def startup(self) -> None:
        self.junk = [[i] for i in range(1000)]  # start-up objects
        if self.fail:
            raise OSError("port taken")

    def serve_forever(self) -> None:
        self.frozen_while_serving = gc.get_freeze_count()

    def shutdown(self) -> None:
        self.shut += 1


def test_startup_objects_are_frozen_out_of_the_collector_before_serving():
    gc.unfreeze()
    try:
        p = _Proc()
        p.install_signal_handlers = lambda: None  # not the main thread's business in a test
        assert p.run() == 0
        assert p.frozen_while_serving >= 1000 and p.shut == 1
    finally:
        gc.unfreeze()


def test_a_failed_startup_is_exit_code_1_and_still_shuts_down():
    p = _Proc(fail=True)
    p.install_signal_handlers = lambda: None
    assert p.run() == 1 and p.shut == 1 and p.frozen_while_serving is None
