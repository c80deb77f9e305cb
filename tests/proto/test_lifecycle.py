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


class _Noisy(_Proc):
    """Its shutdown logs what the real ones log (undeclares at debug); a summary for the stopped line."""

    def shutdown(self) -> None:
        super().shutdown()
        self._log.debug("undeclared")

    def stop_summary(self) -> str:
        return " after 3 cycles"


def test_a_failed_startup_is_exactly_one_line_without_a_stopped_line_after_it(caplog):
    import zenoh

    p = _Noisy(fail=True)
    p.install_signal_handlers = lambda: None
    p.process_name = "clearance test"
    with caplog.at_level(logging.INFO, logger="test"):
        assert p.run() == 1
    assert [r.getMessage() for r in caplog.records] == ["clearance test: cannot start: OSError: port taken"]
    # an error of a dependency: its source locations are cut (e.g. Zenoh's Rust build paths)
    q = _Noisy()
    q.install_signal_handlers = lambda: None
    q.process_name = "clearance test"

    def boom() -> None:
        raise zenoh.ZError("invalid port value at /root/.cargo/git/checkouts/zenoh-x/io/zenoh-link-commons/src/lib.rs:62.")

    q.startup = boom
    caplog.clear()
    with caplog.at_level(logging.INFO, logger="test"):
        assert q.run() == 1
    assert [r.getMessage() for r in caplog.records] == ["clearance test: cannot start: ZError: invalid port value"]


def test_a_clean_run_ends_with_one_stopped_line_with_the_summary(caplog):
    gc.unfreeze()
    try:
        p = _Noisy()
        p.install_signal_handlers = lambda: None
        p.process_name = "clearance test"
        with caplog.at_level(logging.INFO, logger="test"):
            assert p.run() == 0
        assert [r.getMessage() for r in caplog.records] == ["clearance test: stopped after 3 cycles"]
    finally:
        gc.unfreeze()
