"""Same-host lanes (protocol 3): lane files, refs, the probe, and both transports' ends."""

from __future__ import annotations

import os
import stat
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from kcfed.errors import DecodeError
from kcfed.protocol import lane as L  # noqa: N812
from kcfed.protocol.codec import encode
from kcfed.protocol.inbox import Inbox
from kcfed.protocol.keys import Keys
from kcfed.protocol.messages import Hello, ModelResult, Reply, Task, Welcome
from kcfed.protocol.shm import Prepared, ShmPayloads
from kcfed.protocol.transport import SHM_MIN_BYTES
from kcfed.protocol.zenoh_transport import _decode_event, _Lanes


@pytest.fixture
def lane(tmp_path: Path) -> Any:
    ln = L.Lane(str(tmp_path))
    yield ln
    ln.close()


def test_slots_are_private_files_rewritten_two_exchanges_later(lane: L.Lane,
                                                              tmp_path: Path) -> None:
    a, va = lane.acquire(3 << 20)
    va[:3] = b"abc"
    mode = os.stat(tmp_path / a).st_mode
    assert stat.S_IMODE(mode) == 0o600 and len(va) == 3 << 20
    lane.end_exchange()  # a cools
    b, _ = lane.acquire(1 << 20)
    assert b != a  # a may still be read
    lane.end_exchange()  # a is free, b cools
    c, _ = lane.acquire(2 << 20)
    assert c == a  # the free slot that fits
    d, _ = lane.acquire(8 << 20)
    assert d not in (a, b)
    assert lane.files() == 3
    lane.close()
    assert sorted(os.listdir(tmp_path)) == []  # probe and slots unlinked


def test_probe_proves_a_shared_directory_and_user(lane: L.Lane, tmp_path: Path) -> None:
    assert L.check_probe(lane.id, lane.token, str(tmp_path))
    assert not L.check_probe(lane.id, "0" * 32, str(tmp_path))  # wrong token
    assert not L.check_probe(lane.id, lane.token, str(tmp_path / "elsewhere"))
    assert not L.check_probe("../etc/passwd", lane.token, str(tmp_path))
    os.chmod(tmp_path / f"{lane.id}-probe", 0o644)  # readable by others: not a private file
    assert not L.check_probe(lane.id, lane.token, str(tmp_path))


@pytest.mark.parametrize("data", [
    b"KCFL\x00", b"KCFX" + b"\x80", L.LANE_MAGIC + b"\xc1",
    L.encode_ref("../../etc/passwd-1", 10), L.encode_ref("kcfed-lane-1-00-1", 10),
    L.encode_ref("kcfed-lane-1-0123456789abcdef-1", 0),
    L.encode_ref("kcfed-lane-1-0123456789abcdef-1", 10**12),
    L.LANE_MAGIC + __import__("msgpack").packb({"file": "x", "size": 1, "more": 2}),
])
def test_malformed_lane_refs_are_refused(data: bytes) -> None:
    with pytest.raises(DecodeError) as exc:
        L.decode_ref(data, max_bytes=1 << 30)
    assert exc.value.reason == "lane"


def test_a_reader_maps_only_private_files_of_the_expected_lane(lane: L.Lane,
                                                               tmp_path: Path) -> None:
    name, view = lane.acquire(1 << 20)
    view[:5] = b"hello"
    reader = L.LaneReader(str(tmp_path))
    assert bytes(reader.view(name, 5, lane.id)) == b"hello"
    for expected in (None, "kcfed-lane-1-0123456789abcdef"):
        with pytest.raises(DecodeError, match="expected lane"):
            reader.view(name, 5, expected)
    with pytest.raises(DecodeError, match="bytes, file"):
        reader.view(name, (1 << 20) + 1, lane.id)
    other = f"{lane.id}-99"
    (tmp_path / other).write_bytes(b"x" * 10)
    os.chmod(tmp_path / other, 0o644)
    with pytest.raises(DecodeError, match="private file"):
        L.LaneReader(str(tmp_path)).view(other, 5, lane.id)
    link = f"{lane.id}-98"
    os.symlink(tmp_path / name, tmp_path / link)
    with pytest.raises(DecodeError, match="cannot open"):
        L.LaneReader(str(tmp_path)).view(link, 5, lane.id)
    with pytest.raises(DecodeError, match="cannot open"):
        L.LaneReader(str(tmp_path)).view(f"{lane.id}-97", 5, lane.id)  # no such file


def test_sweep_removes_the_files_of_dead_processes_only(lane: L.Lane, tmp_path: Path) -> None:
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"],
                          capture_output=True, text=True, check=True)
    stale = tmp_path / f"kcfed-lane-{int(dead.stdout)}-0123456789abcdef-0"
    stale.write_bytes(b"x")
    name, _ = lane.acquire(1 << 20)  # ours: alive
    assert L.sweep(str(tmp_path)) == 1
    assert not stale.exists() and (tmp_path / name).exists()


def _task(n: int) -> Task:
    rng = np.random.default_rng(n)
    return Task(task_id="t1", server_round=1, op="fit", timeout_s=9,
                models={"m": {"w": rng.standard_normal(n).astype(np.float32),
                              "b": np.arange(7, dtype=np.int64)}})


def test_a_prepared_task_goes_into_the_lane_as_encode_would_write_it(lane: L.Lane,
                                                                    tmp_path: Path) -> None:
    msg = _task(SHM_MIN_BYTES // 4 + 100)
    prep = Prepared(msg, ShmPayloads(False), lane)
    ref = prep.ref()
    assert ref is not None and prep.ref() is ref  # written once for every lane client
    name, size = L.decode_ref(ref, 1 << 30)
    assert bytes(L.LaneReader(str(tmp_path)).view(name, size, lane.id)) == encode(msg)
    assert prep.payload() == encode(msg)  # the zenoh way, for the other clients
    assert Prepared(_task(10), ShmPayloads(False), lane).ref() is None  # small: zenoh's way


class _Payload:
    def __init__(self, data: bytes) -> None:
        self.data = data

    def __len__(self) -> int:
        return len(self.data)

    def as_shm(self) -> None:
        return None

    def to_bytes(self) -> bytes:
        return self.data


class _Sample:
    def __init__(self, key: str, data: bytes) -> None:
        self.key_expr, self.payload = key, _Payload(data)


def _reply_frame() -> tuple[Reply, bytes]:
    delta = np.full(SHM_MIN_BYTES // 4 + 5, 0.5, np.float32)
    msg = Reply(task_id="t1", server_round=1, client_id="c1", op="fit", results={
        "m": ModelResult(num_examples=3, arrays={"w": delta}, arrays_kind="delta")})
    return msg, encode(msg)


def test_the_server_copies_a_lane_reply_and_refuses_one_from_an_unknown_lane(
    lane: L.Lane, tmp_path: Path
) -> None:
    keys = Keys("fed")
    _, frame = _reply_frame()
    name, view = lane.acquire(len(frame))
    view[:] = frame
    lanes = _Lanes(copy=True)
    lanes.reader = L.LaneReader(str(tmp_path))
    q = Inbox()
    sample = _Sample(keys.reply("c1"), L.encode_ref(name, len(frame)))
    _decode_event(q, keys, sample, 1 << 30, from_client=True, lanes=lanes)
    ev = q.get(1)
    assert ev is not None and ev.kind == "rejected" and ev.reason == "lane"  # not announced
    lanes.expected["c1"] = lane.id
    _decode_event(q, keys, sample, 1 << 30, from_client=True, lanes=lanes)
    ev = q.get(1)
    assert ev is not None and ev.kind == "message" and ev.lane and ev.shm
    assert ev.nbytes == len(frame) and ev.finite_checked and ev.nonfinite is None
    w = ev.message.results["m"].arrays["w"]
    view[-4:] = np.float32(np.nan).tobytes()  # the client rewrites its file afterwards
    assert np.all(w == 0.5)  # the server decoded its own copy
    root = w
    while isinstance(root, np.ndarray):
        root = root.base
    assert isinstance(root, bytes)
    _decode_event(q, keys, _Sample(keys.reply("c2"), L.encode_ref(name, len(frame))), 1 << 30,
                  from_client=True, lanes=lanes)
    ev = q.get(1)
    assert ev is not None and ev.kind == "rejected" and ev.reason == "lane"  # c1's lane, not c2's


def test_a_client_decodes_a_lane_task_in_place_once_welcomed(lane: L.Lane,
                                                             tmp_path: Path) -> None:
    keys = Keys("fed")
    msg = _task(SHM_MIN_BYTES // 4 + 100)
    ref = Prepared(msg, ShmPayloads(False), lane).ref()
    assert ref is not None
    lanes = _Lanes(copy=False)
    lanes.reader = L.LaneReader(str(tmp_path))
    seen: list[Any] = []
    q = Inbox()
    welcome = Welcome(client_id="c1", server_id="s", server_round=0, lane=lane.id)

    def on_seen(cid: Any, m: Any) -> None:
        seen.append(m)
        if isinstance(m, Welcome):
            lanes.expected[None] = m.lane

    _decode_event(q, keys, _Sample(keys.task("c1"), ref), 1 << 30, from_client=False,
                  lanes=lanes, seen=on_seen)
    assert q.get(1).reason == "lane"  # before the welcome: no lane expected
    _decode_event(q, keys, _Sample(keys.task("c1"), encode(welcome)), 1 << 30,
                  from_client=False, lanes=lanes, seen=on_seen)
    _decode_event(q, keys, _Sample(keys.task("c1"), ref), 1 << 30, from_client=False,
                  lanes=lanes, seen=on_seen)
    q.get(1)
    ev = q.get(1)
    assert ev is not None and ev.kind == "message" and ev.lane
    got = ev.message.models["m"]
    assert np.array_equal(got["w"], msg.models["m"]["w"]) and not got["w"].flags.writeable
    assert np.array_equal(got["b"], msg.models["m"]["b"])


def test_hello_and_welcome_carry_lane_ids_or_nothing() -> None:
    assert Hello(client_id="c").lane == "" and Welcome(client_id="c", server_id="s",
                                                       server_round=0).lane == ""
    Hello(client_id="c", lane="kcfed-lane-12-0123456789abcdef", lane_token="a" * 32)
    for bad in ({"lane": "/dev/shm/x"}, {"lane_token": "xyz"}):
        with pytest.raises(ValueError):
            Hello(client_id="c", **bad)


def test_a_full_directory_sends_through_zenoh_instead(lane: L.Lane, tmp_path: Path,
                                                      monkeypatch: pytest.MonkeyPatch) -> None:
    def full(fd: int, offset: int, size: int) -> None:
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(L.os, "posix_fallocate", full)
    msg = _task(SHM_MIN_BYTES // 4 + 100)
    prep = Prepared(msg, ShmPayloads(False), lane)
    assert prep.ref() is None and prep.payload() == encode(msg)
    assert sorted(os.listdir(tmp_path)) == [f"{lane.id}-probe"]  # no half-made slot left


def test_any_failure_to_map_a_lane_file_is_a_rejection(lane: L.Lane, tmp_path: Path,
                                                       monkeypatch: pytest.MonkeyPatch) -> None:
    keys = Keys("fed")
    lanes = _Lanes(copy=True)
    lanes.expected["c1"] = lane.id

    def broken(*args: Any) -> memoryview:
        raise ValueError("mmap length is greater than file size")

    monkeypatch.setattr(lanes.reader, "view", broken)
    q = Inbox()
    ref = L.encode_ref(f"{lane.id}-0", 4096)
    _decode_event(q, keys, _Sample(keys.reply("c1"), ref), 1 << 30, from_client=True,
                  lanes=lanes)
    ev = q.get(1)
    assert ev is not None and ev.kind == "rejected" and ev.reason == "lane"
    assert q.queued_bytes == 0  # nothing reserved for it


def test_a_client_reuses_a_reply_slot_two_large_replies_later(lane: L.Lane) -> None:
    from kcfed.protocol.zenoh_transport import ZenohClientTransport

    t = object.__new__(ZenohClientTransport)  # its lane end only, no zenoh session
    t.lane, t._lanes, t._slot = lane, _Lanes(copy=False), None
    assert t.reply_buffer(2 << 20) is None  # not welcomed with a lane yet
    t._lanes.expected[None] = "kcfed-lane-1-0123456789abcdef"
    assert t.reply_buffer(1000) is None  # small: through zenoh
    names = []
    for _ in range(3):
        view = t.reply_buffer(2 << 20)
        assert view is not None and t._slot is not None and t._slot[0] is view
        names.append(t._slot[1])
    assert names[0] != names[1] and names[2] == names[0]
