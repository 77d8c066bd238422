"""Fuzz a live federation: >10,000 malformed messages on the server's and a client's keys.

A raw zenoh session (the attacker; no access control in this test) publishes, during the rounds,
garbage and almost-valid frames on ``reply/<id>``, ``hello/<id>`` and a client's ``task/<id>``.
Each message in the catalogue carries the reason it must be rejected with, taken from the codec
for decode-level faults and from the engine's rules for the others (unknown task, another
client's id, a message kind a client may not send). The run passes if no peer crashes or hangs,
every message is counted under exactly that reason (server: the metrics log; client: its exit
summary), and the final model is bit for bit the one of the same run without the fuzz.

The fuzz never sends a well-formed reply to a task that is pending: without access control an
attacker that can do that can also send a plausible poisoned delta, and only authentication (ACL
on ``reply/<id>``) stops that; see :mod:`kcfed.server.checks` on why a reply tied to a pending
task settles it.
"""

from __future__ import annotations

import json
import re
import struct
import time
from collections import Counter
from collections.abc import Iterator
from pathlib import Path

import msgpack
import numpy as np
import pytest
import zenoh
from conftest import read_metrics
from test_faults import toy, wait_for

from kcfed.atomic import read_npz
from kcfed.errors import ProtocolError
from kcfed.launch import Federation
from kcfed.protocol.codec import decode, decode_head, encode
from kcfed.protocol.keys import Keys
from kcfed.protocol.link import build_config
from kcfed.protocol.messages import ErrorMsg, Hello, ModelResult, Reply, Status, Task, Welcome

pytestmark = pytest.mark.slow

MAX_MB = 1
TARGETS = {"a": 1.0, "b": 2.0, "c": 3.0}
SIZE = 1000  # the toy model: w, float32[1000]

Fuzz = tuple[str, bytes, str]  # (key, payload, expected rejection reason)


def frame(head: object, tensors: bytes = b"", *, magic: bytes = b"KCF\x01") -> bytes:
    """A frame laid out as the codec's docstring says, around any msgpack head.

    ``tensors`` is the tensor section for hand-made array headers; a numpy array left in the
    head (at most one) is laid out at offset 0 instead.
    """

    def ext_of(obj: object) -> object:
        nonlocal tensors
        if not isinstance(obj, np.ndarray):
            raise TypeError(type(obj).__name__)
        tensors = obj.tobytes()
        return ext(obj.dtype.str, list(obj.shape), 0, obj.nbytes)

    packed = msgpack.packb(head, use_bin_type=True, default=ext_of)
    out = struct.pack("<4sI", magic, len(packed)) + packed
    if tensors:
        out += b"\0" * (-len(out) % 64) + tensors
    return out


def ext(dtype: str, shape: list[int], off: int, nbytes: int) -> msgpack.ExtType:
    return msgpack.ExtType(1, msgpack.packb([dtype, shape, off, nbytes], use_bin_type=True))


def decode_reason(payload: bytes, max_bytes: int) -> str | None:
    try:
        decode(payload, max_bytes=max_bytes)
    except ProtocolError as exc:
        return exc.reason
    return None


def catalogue(keys: Keys, rng: np.random.Generator) -> Iterator[Fuzz]:
    """One round of every kind of fault, against the server's keys and client a's task key."""
    w = rng.normal(size=SIZE).astype(np.float32)
    reply = Reply(task_id=f"fuzz-{rng.integers(1 << 30)}", server_round=1, client_id="a",
                  op="fit", results={"global": ModelResult(num_examples=10, arrays={"w": w},
                                                           arrays_kind="delta")})
    good = bytes(encode(reply))
    head = decode_head(good)
    task = Task(task_id="fuzz-task", server_round=1, op="fit", models={"global": {"w": w}},
                timeout_s=30)
    good_task = bytes(encode(task))
    task_head = decode_head(good_task)
    body = w.tobytes()
    for key in (keys.reply("a"), keys.reply("b"), keys.hello("c"), keys.task("a")):
        k = keys.task("a") == key
        base, base_head = (good_task, task_head) if k else (good, head)
        yield key, bytes(rng.integers(0, 256, rng.integers(0, 300), dtype=np.uint8)), ""
        yield key, base[: int(rng.integers(0, len(base)))], ""  # truncated
        yield key, base + b"\0" * int(rng.integers(1, 64)), "length_mismatch"  # trailing bytes
        flipped = bytearray(base)
        head_len = struct.unpack_from("<I", base, 4)[0]
        flipped[int(rng.integers(8, 8 + head_len))] ^= 1 << int(rng.integers(8))  # in the head
        yield key, bytes(flipped), ""
        yield key, msgpack.packb({"kind": "reply", "protocol": 1}), "not_msgpack"  # no frame
        yield key, frame([1, 2, 3]), "not_msgpack"  # valid msgpack, not a map
        yield key, frame("reply"), "not_msgpack"
        yield key, frame({"kind": "reply"}, magic=b"KCF\x02"), "not_msgpack"
        yield key, frame({"kind": "bogus", "protocol": 1}), "unknown_kind"
        yield key, frame({"protocol": 1}), "unknown_kind"
        yield key, frame({**base_head, "kind": 7}), "unknown_kind"
        yield key, frame({**base_head, "protocol": 1}), "version"  # an older peer's
        yield key, frame({**{k2: v for k2, v in base_head.items() if k2 != "protocol"}}), "version"
        yield key, frame({**base_head, "evil": True}), "invalid_fields"  # extra field
        yield key, frame({k2: v for k2, v in base_head.items() if k2 != "task_id"}), (
            "invalid_fields")  # missing field
        yield key, frame({**base_head, "server_round": -1}), "invalid_fields"
        field = "models" if k else "results"

        def arr(e: msgpack.ExtType, head: dict = base_head, k: bool = k, f: str = field) -> dict:
            model = head[f]["global"]  # a task's {name: array}, a reply's ModelResult
            return {"global": {**model, "w": e} if k else {**model, "arrays": {"w": e}}}

        for dtype in (">f4", "|O", "<c8", "<V4"):
            yield key, frame({**base_head, field: arr(ext(dtype, [SIZE], 0, 4 * SIZE))}, body), (
                "dtype")
        yield key, frame({**base_head, field: arr(ext("<f4", [SIZE], 0, 4 * SIZE - 4))}, body), (
            "length_mismatch")  # shape vs byte length
        yield key, frame({**base_head, field: arr(ext("<f4", [SIZE + 1], 0, 4 * SIZE + 4))},
                         body), "length_mismatch"  # runs past the end
        yield key, frame({**base_head, field: arr(ext("<f4", [-1], 0, 4))}, body), "bad_array"
        yield key, frame({**base_head, field: arr(msgpack.ExtType(9, b""))}, body), "bad_array"
        yield key, frame({**base_head, field: arr(msgpack.ExtType(1, b"\xc1"))}, body), (
            "bad_array")
        if k:  # messages a client may not be sent on its task key
            yield key, bytes(encode(Status(server_id="x", state="finished", server_round=9,
                                           num_rounds=9, num_clients=0))), "wrong_key"
            yield key, bytes(encode(Welcome(client_id="z", server_id="x", server_round=0))), (
                "client_mismatch")
            yield key, good, "unexpected_kind"
            continue
        # well-formed messages the server cannot tie to a pending task; a reply or error on a
        # hello key, or a hello on a reply key, is on the wrong key whatever it says
        cid = keys.client_of(key)
        on_hello = key == keys.hello(cid)
        nan = w.copy()
        nan[int(rng.integers(SIZE))] = rng.choice([np.nan, np.inf, -np.inf])
        for arrays in ({"w": w}, {"w": nan}, {"w": w * 1e30}):
            r = reply.model_copy(update={
                "client_id": cid, "task_id": f"fuzz-{rng.integers(1 << 30)}",
                "results": {"global": ModelResult(num_examples=10, arrays=arrays,
                                                  arrays_kind="delta")}})
            yield key, bytes(encode(r)), "wrong_key" if on_hello else "unknown_task"
        other = "b" if cid != "b" else "a"
        yield key, bytes(encode(reply.model_copy(update={"client_id": other}))), (
            "wrong_key" if on_hello else "client_mismatch")
        yield key, bytes(encode(Hello(client_id=other))), (
            "client_mismatch" if on_hello else "wrong_key")
        if not on_hello:
            yield key, bytes(encode(Hello(client_id=cid))), "wrong_key"
        yield key, bytes(encode(ErrorMsg(client_id=cid, task_id="nope", code="oops"))), (
            "wrong_key" if on_hello else "client_reported_oops")
        yield key, good_task, "unexpected_kind"
        yield keys.reply("-bad"), bytes(encode(reply)), "bad_key"
        if rng.random() < 0.1:  # a few oversized ones (~1 MiB each)
            big = bytes(MAX_MB * 1024 * 1024)
            yield key, bytes(encode(Hello(client_id=cid))) + big, "too_large"


ENGINE_REASONS = {"unknown_task", "client_mismatch", "client_reported_oops", "unexpected_kind",
                  "bad_key", "wrong_key"}
"""Rejections of well-formed messages (by the engine or the client loop, not the codec)."""


def build_fuzz(keys: Keys, n_min: int, seed: int = 0) -> list[Fuzz]:
    """At least ``n_min`` messages; blanks in the catalogue filled with the codec's reason."""
    rng = np.random.default_rng(seed)
    out: list[Fuzz] = []
    while len(out) < n_min:
        for key, payload, reason in catalogue(keys, rng):
            server = "/task/" not in key
            got = decode_reason(payload, MAX_MB * 1024 * 1024 if server else 512 << 20)
            if not reason:  # random bytes, cuts, bit flips: whatever the codec says
                if got is None:
                    continue  # a bit flip that left a valid message: not a fault
                reason = got
            else:  # the catalogue and the codec agree
                assert got == (None if reason in ENGINE_REASONS else reason), (key, reason, got)
            out.append((key, payload, reason))
    return out


def run(fed: Federation, fuzz: list[Fuzz] | None) -> tuple[dict, dict[str, Counter], float]:
    """A 4-round FedAvg run of three deterministic toy clients; fuzz during round 1 if given."""
    state = fed.workdir / "state"
    fed.start_server(rounds=4, min_clients=3, state=state, round_timeout=60, join_timeout=60,
                     extra=["--max-message-mb", str(MAX_MB)])
    for n, target in TARGETS.items():
        fed.start_client(n, app="apps:make_client", extra=toy(target, 1.0))
    elapsed = 0.0
    if fuzz:
        conf = build_config(mode="client", connect=[fed.endpoint], connect_timeout_s=10)
        with zenoh.open(conf) as session:
            pubs = {key: session.declare_publisher(key,
                                                   congestion_control=zenoh.CongestionControl.BLOCK,
                                                   reliability=zenoh.Reliability.RELIABLE)
                    for key in {k for k, _, _ in fuzz}}
            wait_for(lambda: "round 1: fit" in fed.procs["a"].output(), 60, "round 1")
            t0 = time.monotonic()
            for key, payload, _ in fuzz:
                pubs[key].put(payload)
            elapsed = time.monotonic() - t0
            # A put returns once queued: closing the session now would drop what is still in
            # its queue (a flake, ~1 % of the messages, once in a few runs). It stays open
            # until the federation is over.
            fed.wait_server(timeout=120)
            for p in pubs.values():
                p.undeclare()
    else:
        fed.wait_server(timeout=120)
    assert fed.wait_clients(timeout=30) == dict.fromkeys(TARGETS, 0)
    records = read_metrics(state)
    client_rej = {}
    for n in TARGETS:
        m = re.search(rf"client {n} rejected \d+ messages by reason: (\{{.*\}})",
                      fed.procs[n].output())
        assert m, fed.procs[n].output()[-1500:]
        client_rej[n] = Counter(json.loads(m.group(1)))
    return {"records": records, "model": read_npz(state / "global_model.npz")}, client_rej, elapsed


def test_fuzzed_federation_rejects_everything_and_computes_the_same_model(
    fed: Federation, tmp_path: Path
) -> None:
    keys = Keys(fed.federation)
    fuzz = build_fuzz(keys, 10_000)
    expect_server = Counter(r for k, _, r in fuzz if "/task/" not in k)
    expect_client = Counter(r for k, _, r in fuzz if "/task/" in k)

    base_fed = Federation(tmp_path / "baseline", env={"PYTHONPATH": fed.env["PYTHONPATH"]})
    try:
        baseline, base_rej, _ = run(base_fed, None)
    finally:
        base_fed.stop()
    assert all(not c for c in base_rej.values())
    assert baseline["records"][-1]["rejections"] == {}

    fuzzed, client_rej, elapsed = run(fed, fuzz)
    end = fuzzed["records"][-1]
    rounds = [r for r in fuzzed["records"] if r["event"] == "round"]
    print(f"\nfuzz: {len(fuzz)} messages published in {elapsed:.2f} s"
          f" ({len(fuzz) / elapsed:.0f}/s); server rejected {sum(end['rejections'].values())}"
          f" by reason {dict(sorted(end['rejections'].items()))};"
          f" client a rejected {sum(client_rej['a'].values())}"
          f" by reason {dict(sorted(client_rej['a'].items()))};"
          f" round durations {[r['duration_s'] for r in rounds]}"
          f" (baseline {[r['duration_s'] for r in baseline['records'] if r['event'] == 'round']})")
    assert len(fuzz) >= 10_000
    # every message counted under its reason: the end record, and the last round's running total
    assert Counter(end["rejections"]) == expect_server
    assert Counter(rounds[-1]["rejections_total"]) == expect_server
    assert client_rej["a"] == expect_client
    assert not client_rej["b"] and not client_rej["c"]
    assert end["failures"] == {} and all(r["failures"] == {} for r in rounds)
    assert all(sorted(r["fit_clients"]) == sorted(TARGETS) for r in rounds)
    # the aggregate is bit for bit that of the run without the fuzz
    assert baseline["model"].keys() == fuzzed["model"].keys()
    for name, a in baseline["model"].items():
        b = fuzzed["model"][name]
        assert a.dtype == b.dtype and a.tobytes() == b.tobytes(), name
