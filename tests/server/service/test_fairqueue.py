"""The distance queryable's fair queue (server/service/fairqueue.py): per-client rings, round robin."""
from __future__ import annotations

import threading

import numpy as np

from clearance.server.service.fairqueue import ANONYMOUS, MAX_ID_CHARS, FairQueue, client_id_of


def _drain(fq: FairQueue) -> list:
    out = []
    while len(fq):
        out.append(fq.get())
    return out


def test_a_full_ring_drops_only_its_own_clients_oldest():
    fq: FairQueue = FairQueue(per_client=4)
    assert fq.put("steady", "s0") == ("steady", None)
    dropped = [fq.put("flood", f"f{i}")[1] for i in range(100)]
    assert dropped[:4] == [None] * 4 and dropped[4:] == [f"f{i}" for i in range(96)]  # its own, oldest first
    assert fq.pending() == {"steady": 1, "flood": 4}
    assert fq.dropped == {"flood": 96}
    # the steady client's query is served first or second, never pushed out
    assert _drain(fq) == [("steady", "s0"), ("flood", "f96"), ("flood", "f97"), ("flood", "f98"), ("flood", "f99")]


def test_round_robin_a_query_waits_behind_at_most_one_of_each_other_client():
    rng = np.random.default_rng(0)
    for _ in range(200):  # random interleavings of puts of 5 clients
        fq: FairQueue = FairQueue(per_client=16)
        clients = [f"c{i}" for i in range(5)]
        for k in range(int(rng.integers(1, 80))):
            fq.put(str(rng.choice(clients)), k)
        fq.put("late", "x")
        order = _drain(fq)
        before = [c for c, _ in order[: [i for i, (c, _) in enumerate(order) if c == "late"][0]]]
        assert len(before) == len(set(before)) <= 5  # at most one of each other client before it
        # and each client's own items come out in the order they went in
        for c in clients:
            mine = [x for cc, x in order if cc == c]
            assert mine == sorted(mine)


def test_ids_beyond_max_clients_share_the_anonymous_queue_and_ids_are_cut():
    fq: FairQueue = FairQueue(per_client=2, max_clients=3)
    for c in ("a", "b", "c"):
        fq.put(c, c)
    assert fq.put("d", "d") == (ANONYMOUS, None)  # no room for a fourth id
    assert fq.put("e", "e") == (ANONYMOUS, None)
    assert fq.put("f", "f") == (ANONYMOUS, "d")  # the shared ring is full: its oldest goes
    _drain(fq)
    assert fq.put("d", "d2") == ("d", None)  # queues are freed once empty
    long = "x" * 200
    assert fq.put(long, 1)[0] == "x" * MAX_ID_CHARS


def test_get_on_an_empty_queue_is_none_and_close_returns_the_rest():
    fq: FairQueue = FairQueue()
    assert fq.get() is None  # the daemon's loop then waits on Zenoh's FIFO, not here
    fq.put("a", 1)
    assert fq.get() == ("a", 1) and fq.get() is None
    fq.put("b", 2)
    fq.put("b", 3)
    assert fq.close() == [2, 3]
    assert fq.get() is None
    assert fq.put("c", 4) == ("c", 4)  # after close: handed back, to be finalised by the caller


def test_puts_from_many_threads_lose_nothing():
    fq: FairQueue = FairQueue(per_client=10_000)

    def put(c: str) -> None:
        for k in range(2000):
            fq.put(c, k)

    ts = [threading.Thread(target=put, args=(f"c{i}",)) for i in range(4)]
    for t in ts:
        t.start()
    for t in ts:
        t.join()
    got = _drain(fq)
    assert len(got) == 8000
    for i in range(4):
        assert [x for c, x in got if c == f"c{i}"] == list(range(2000))


class _Params:
    def __init__(self, d: dict) -> None:
        self.d = d

    def get(self, k: str):
        return self.d.get(k)

    def __bool__(self) -> bool:
        return bool(self.d)


def test_client_id_of_reads_the_selector_parameter():
    import zenoh

    assert client_id_of(zenoh.Parameters("client=hmi-1")) == "hmi-1"
    assert client_id_of(zenoh.Parameters("a=1;client=x")) == "x"
    assert client_id_of(zenoh.Parameters("")) == ANONYMOUS
    assert client_id_of(None) == ANONYMOUS
    assert client_id_of(_Params({"client": ""})) == ANONYMOUS
