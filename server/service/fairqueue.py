"""Fair service of distance queries: one queue per client, served round robin.

Every distance query carries its sender's client id (the selector parameter
``client=<id>``, README "Wire protocol"; a query without one counts as the
client ``""``, which every such raw client shares). Each client has a ring of
``per_client`` queries: when its ring is full, *its own* oldest query is
dropped (stale at 100 Hz) — never another client's. The loop takes the oldest
query of the next client in turn, so a client's query waits behind at most one
query of each other client with queries queued, however many they sent.

At most ``max_clients`` ids hold a queue at a time (an id's queue is removed
once empty); a query with a new id beyond that joins the shared ``""`` queue,
so memory stays bounded whatever ids a peer makes up. The id is what the
client says it is: this is fairness between well-meaning clients (a runaway
loop, an overloaded tool), not a defence against a hostile peer — access
control (README "Access control") keeps those out.

Thread-safe. The daemon's distance loop does both: before each query it
serves it ``put``s every query that has arrived in Zenoh's FIFO, then takes
the next with ``get``.
"""
from __future__ import annotations

import threading
from collections import deque
from typing import Any, Generic, TypeVar

from clearance.proto.keys import CLIENT_PARAMETER

T = TypeVar("T")

#: The id of queries that carry none.
ANONYMOUS = ""
#: Longest client id kept (longer ones are cut there).
MAX_ID_CHARS = 64


class FairQueue(Generic[T]):
    """Per-client rings served round robin (module docstring).

    per_client : capacity of each client's ring (a full ring drops its oldest).
    max_clients : ids that may hold a queue at once (beyond: the shared "" queue).
    """

    def __init__(self, per_client: int = 16, max_clients: int = 64) -> None:
        if per_client < 1 or max_clients < 1:
            raise ValueError(f"per_client and max_clients: expected >= 1, got {per_client}, {max_clients}")
        self.per_client = per_client
        self.max_clients = max_clients
        self._queues: dict[str, deque] = {}
        self._turn: deque[str] = deque()  # ids with queued items, in serving order
        self._lock = threading.Lock()
        self._closed = False
        self.dropped: dict[str, int] = {}  # per id, since start (read for logs and tests)

    def put(self, client: str, item: T) -> tuple[str, T | None]:
        """Queue ``item`` for ``client``; returns (the id it was queued under, the item it
        pushed out of that client's full ring, or None). After ``close``: (id, item) itself."""
        client = client[:MAX_ID_CHARS]
        with self._lock:
            if self._closed:
                return client, item
            q = self._queues.get(client)
            if q is None:
                if len(self._queues) >= self.max_clients and client != ANONYMOUS:
                    client = ANONYMOUS
                    q = self._queues.get(client)
                if q is None:
                    q = self._queues[client] = deque()
                    self._turn.append(client)
            out = None
            if len(q) >= self.per_client:
                out = q.popleft()
                if len(self.dropped) > 4 * self.max_clients and client not in self.dropped:
                    self.dropped.clear()  # informative counts; bounded whatever ids come and go
                self.dropped[client] = self.dropped.get(client, 0) + 1
            q.append(item)
            return client, out

    def get(self) -> tuple[str, T] | None:
        """The next (client id, item) in round-robin order, or None when nothing is queued."""
        with self._lock:
            if not self._turn:
                return None
            client = self._turn.popleft()
            q = self._queues[client]
            item = q.popleft()
            if q:
                self._turn.append(client)  # more queued: its next one after everyone else's
            else:
                del self._queues[client]
            return client, item

    def close(self) -> list[T]:
        """No more puts (``put`` hands its item back). The items still queued are
        returned (for the caller to finalise)."""
        with self._lock:
            self._closed = True
            left = [x for q in self._queues.values() for x in q]
            self._queues.clear()
            self._turn.clear()
            return left

    def pending(self) -> dict[str, int]:
        """Queued items per client id (a snapshot)."""
        with self._lock:
            return {k: len(v) for k, v in self._queues.items()}

    def __len__(self) -> int:
        with self._lock:
            return sum(len(v) for v in self._queues.values())


def client_id_of(parameters: Any) -> str:
    """The ``client`` selector parameter of a query (its Parameters), or ANONYMOUS."""
    try:
        v = parameters.get(CLIENT_PARAMETER) if parameters else None
    except Exception:  # a malformed selector: treat as anonymous
        return ANONYMOUS
    return v or ANONYMOUS
