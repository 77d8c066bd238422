"""Chunked frames: splitting, reassembly, hostile chunks, and both transports over zenoh."""

from __future__ import annotations

import time
from typing import Any

import numpy as np
import pytest
from loopback import free_port, session

from kcfed.errors import ProtocolError
from kcfed.protocol.chunks import (
    CHUNK_HEADER_BYTES,
    MAX_CHUNK_BYTES,
    Reassembler,
    is_chunk,
    should_chunk,
    split,
)
from kcfed.protocol.codec import decode, encode
from kcfed.protocol.keys import Keys
from kcfed.protocol.messages import Hello, ModelResult, Reply, Task
from kcfed.protocol.zenoh_transport import ZenohClientTransport, ZenohServerTransport


def _frame(n: int = 10_000, seed: int = 0) -> bytes:
    return np.random.default_rng(seed).integers(0, 256, n, dtype=np.uint8).tobytes()


def _feed_all(r: Reassembler, sender: str, parts: list[bytes]) -> list[bytes | None]:
    return [r.feed(sender, p) for p in parts]


@pytest.mark.parametrize("n,size", [(10_000, 1000), (10_001, 1000), (999, 1000), (1, 7),
                                    (0, 5)])
def test_split_and_reassemble_bit_for_bit(n: int, size: int) -> None:
    frame = _frame(n)
    parts = split(frame, size)
    assert len(parts) == max(1, -(-n // size))
    assert all(is_chunk(p) and len(p) <= size + CHUNK_HEADER_BYTES for p in parts)
    out = _feed_all(Reassembler(1 << 20), "a", parts)
    assert out[:-1] == [None] * (len(parts) - 1)
    assert out[-1] == frame


def test_interleaved_senders_are_kept_apart() -> None:
    r = Reassembler(1 << 20)
    a, b = _frame(5000, 1), _frame(7000, 2)
    pa, pb = split(a, 1000), split(b, 1000)
    got = {}
    for i in range(max(len(pa), len(pb))):
        for name, parts in (("a", pa), ("b", pb)):
            if i < len(parts):
                whole = r.feed(name, parts[i])
                if whole is not None:
                    got[name] = whole
    assert got == {"a": a, "b": b}
    assert r.pending() == 0


def test_should_chunk_leaves_small_frames_whole() -> None:
    assert not should_chunk(2000, 1000)
    assert should_chunk(2001, 1000)
    assert not should_chunk(10**9, 0)


def test_a_missing_chunk_drops_the_frame_and_the_next_one_arrives() -> None:
    r = Reassembler(1 << 20)
    first, second = split(_frame(5000, 1), 1000), split(_frame(3000, 2), 1000)
    r.feed("a", first[0])
    with pytest.raises(ProtocolError, match="chunk 2 of frame") as exc:
        r.feed("a", first[2])
    assert exc.value.reason == "chunk"
    assert r.pending() == 0 and r.dropped == 1
    assert _feed_all(r, "a", second)[-1] == _frame(3000, 2)


def test_a_new_frame_replaces_an_unfinished_one() -> None:
    r = Reassembler(1 << 20)
    r.feed("a", split(_frame(5000, 1), 1000)[0])
    assert _feed_all(r, "a", split(_frame(3000, 2), 1000))[-1] == _frame(3000, 2)
    assert r.dropped == 1


def test_forget_drops_a_partial_frame() -> None:
    r = Reassembler(1 << 20)
    r.feed("a", split(_frame(5000), 1000)[0])
    r.forget("a")
    assert r.pending() == 0 and r.dropped == 1
    with pytest.raises(ProtocolError):
        r.feed("a", split(_frame(5000), 1000)[1])


def _chunk(mid: int, index: int, count: int, total: int, body: bytes) -> bytes:
    import struct

    return struct.pack("<4sQIIQ", b"KCFC", mid, index, count, total) + body


@pytest.mark.parametrize("data,reason", [
    (b"KCFC" + b"\0" * 4, "chunk"),                        # shorter than a header
    (_chunk(1, 0, 2, 10**12, b"x" * 100), "too_large"),    # announces more than the limit
    (_chunk(1, 2, 2, 200, b"x" * 100), "chunk"),           # index past the count
    (_chunk(1, 0, 0, 0, b""), "chunk"),                    # no chunks
    (_chunk(1, 0, 3, 200, b"x" * 100), "chunk"),           # 3 chunks of 100 cannot hold 200
    (_chunk(1, 0, 2, 300, b"x" * 100), "chunk"),           # 2 chunks of 100 cannot hold 300
    (_chunk(1, 1, 2, 200, b"x" * 100), "chunk"),           # no first chunk
    (_chunk(1, 0, 1, 200, b"x" * 100), "chunk"),           # a single chunk shorter than its total
])
def test_hostile_chunks_are_refused_by_reason(data: bytes, reason: str) -> None:
    r = Reassembler(1 << 20)
    with pytest.raises(ProtocolError) as exc:
        r.feed("a", data)
    assert exc.value.reason == reason
    assert r.pending() == 0


def test_chunks_that_disagree_with_their_first_are_refused() -> None:
    r = Reassembler(1 << 20)
    r.feed("a", _chunk(7, 0, 3, 250, b"x" * 100))
    with pytest.raises(ProtocolError, match="count or size"):
        r.feed("a", _chunk(7, 1, 3, 260, b"x" * 100))
    r.feed("a", _chunk(8, 0, 3, 250, b"x" * 100))
    with pytest.raises(ProtocolError, match="holds 90 bytes, 100 due"):
        r.feed("a", _chunk(8, 1, 3, 250, b"x" * 90))
    r.feed("a", _chunk(9, 0, 3, 250, b"x" * 100))
    r.feed("a", _chunk(9, 1, 3, 250, b"x" * 100))
    with pytest.raises(ProtocolError, match="holds 60 bytes, 50 due"):
        r.feed("a", _chunk(9, 2, 3, 250, b"x" * 60))
    r.feed("a", _chunk(10, 0, 2, 150, b"x" * 100))
    with pytest.raises(ProtocolError, match="chunk 1 of frame b where chunk 1 of a was due"):
        r.feed("a", _chunk(11, 1, 2, 150, b"x" * 50))  # another frame's id


def test_memory_grows_with_what_arrived_not_with_what_was_announced() -> None:
    r = Reassembler(1 << 30)
    r.feed("a", _chunk(1, 0, 256, 1 << 30, b"x" * MAX_CHUNK_BYTES))
    part = r._partial["a"]
    assert sum(len(p) for p in part.parts) == MAX_CHUNK_BYTES
    with pytest.raises(ProtocolError, match="over"):
        Reassembler(1 << 30).feed("b", _chunk(1, 0, 2, 1 << 29, b"x" * (MAX_CHUNK_BYTES + 1)))
    with pytest.raises(ValueError):
        split(b"abc", MAX_CHUNK_BYTES + 1)


# -- over zenoh: a router session and client sessions on loopback ----------------------------
def _next(t: Any, timeout: float = 20.0) -> Any:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        ev = t.next_event(0.2)
        if ev is not None and ev.kind in ("message", "rejected"):
            return ev
    raise AssertionError("no message in time")


def _arrays(seed: int) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    return {"w": rng.standard_normal((300, 200)).astype(np.float32),
            "b": rng.standard_normal(77).astype(np.float32)}


def test_tasks_and_replies_travel_in_chunks_over_zenoh() -> None:
    port = free_port()
    keys = Keys("chunktest")
    arrays = _arrays(3)  # 240 kB: 30 chunks of 8 KiB
    task = Task(task_id="t", server_round=1, op="fit", models={"m": arrays}, timeout_s=60)
    with session("router", port) as s0, session("client", port) as s1, \
            session("client", port) as s2:
        server = ZenohServerTransport(s0, keys, shm=False, chunk_bytes=8192)
        clients = [ZenohClientTransport(s, keys, f"c{i}", shm=False, chunk_bytes=8192)
                   for i, s in enumerate((s1, s2))]
        seen: list[str] = []
        spy = s0.declare_subscriber(keys.task("*"), lambda s: seen.append(str(s.key_expr)))
        try:
            time.sleep(0.5)  # subscriptions propagate
            router = str(s0.info.zid())
            assert clients[0].hello_fields() == {"router": router}  # no lane: shm is off
            server._seen("c0", Hello(client_id="c0", router=router))
            server._seen("c1", Hello(client_id="c1", router="ab" * 16))
            assert server.routes == {"c0": router, "c1": "ab" * 16}
            server._seen("c1", Hello(client_id="c0", router="cd" * 16))  # on another's key
            assert server.routes == {"c0": router}
            server.send_many(["c0", "c1"], server.prepare_message(task))
            for c in clients:
                ev = _next(c)
                assert ev.kind == "message"
                got = ev.message.models["m"]
                assert {k: v.tobytes() for k, v in got.items()} == {
                    k: v.tobytes() for k, v in arrays.items()}
            # round-robin: the clients' chunks alternate (the spy's callback runs on a thread
            # of its own, so its count may trail what the clients already assembled)
            end = time.monotonic() + 20
            while len(seen) < 60 and time.monotonic() < end:
                time.sleep(0.05)
            assert len(seen) >= 60, len(seen)
            assert seen[:4] == [keys.task("c0"), keys.task("c1")] * 2
            reply = Reply(task_id="t", server_round=1, client_id="c1", op="fit",
                          results={"m": ModelResult(num_examples=3, arrays=_arrays(4),
                                                    arrays_kind="delta")})
            frame = encode(reply)
            clients[1].send_reply(frame)
            ev = _next(server)
            assert ev.kind == "message" and ev.client_id == "c1" and ev.nbytes == len(frame)
            assert encode(ev.message) == frame
            # a chunk out of turn on a client's reply key is refused by reason, and counted once
            parts = split(frame, 8192)
            s2.put(keys.reply("c1"), parts[0])
            s2.put(keys.reply("c1"), parts[2])
            ev = _next(server)
            assert ev.kind == "rejected" and ev.reason == "chunk" and ev.client_id == "c1"
            assert server.chunks.pending() == 0
            # a small frame still goes whole
            small = encode(Task(task_id="u", server_round=1, op="evaluate", timeout_s=5))
            server.send_many(["c0"], small)
            assert decode(encode(_next(clients[0]).message)) == decode(small)
        finally:
            spy.undeclare()
            for c in clients:
                c.close()
            server.close()


def test_clients_behind_one_site_router_get_a_frame_one_after_another() -> None:
    from kcfed.protocol.chunks import chunk_order

    routes = {"a1": "aa", "a2": "aa", "b1": "bb", "b2": "bb", "h1": "11", "h2": "11"}
    order = list(chunk_order(["a1", "a2", "b1", "b2", "h1", "h2", "x"], ["p0", "p1"], routes,
                             own_routers={"11"}))
    assert sorted(order) == sorted((c, p) for c in routes.keys() | {"x"} for p in ("p0", "p1"))
    # a site's clients in turn; sites, clients of the sender's own router and clients that
    # named no router side by side, chunk by chunk
    assert order[:5] == [("a1", "p0"), ("b1", "p0"), ("h1", "p0"), ("h2", "p0"), ("x", "p0")]
    assert [c for c, _ in order if c in ("a1", "a2")] == ["a1", "a1", "a2", "a2"]
    assert [p for c, p in order if c == "h1"] == ["p0", "p1"]
    # no routes: plain round-robin
    assert list(chunk_order(["a", "b"], [0, 1], {})) == [("a", 0), ("b", 0), ("a", 1), ("b", 1)]
