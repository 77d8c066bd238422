"""The benchmarks' fast paths are correct, and every benchmark still runs (at a tiny size).

No figure is checked here: timings belong in ``bench/RESULTS.md``, not in a test. The Flower
parts run only where ``bench/.venv-flwr`` has flwr (CI does not need it).
"""

from __future__ import annotations

import math
import os
import struct
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import msgpack
import numpy as np
import pytest
import zenoh
from loopback import free_port, session

from kcfed.protocol import codec
from kcfed.protocol.codec import decode, encode
from kcfed.protocol.keys import Keys
from kcfed.protocol.messages import ModelResult, Reply, Status, Task
from kcfed.protocol.messages import all_finite as _all_finite
from kcfed.protocol.shm import ShmPayloads
from kcfed.protocol.transport import SHM_MIN_BYTES
from kcfed.protocol.zenoh_transport import ZenohClientTransport, ZenohServerTransport

REPO = Path(__file__).resolve().parent.parent
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from bench import aggregate as bench_aggregate  # noqa: E402
from bench import codec as bench_codec  # noqa: E402
from bench import (  # noqa: E402
    round_overhead,
    round_timeline,
    scale,
    tables,
    train,
    wan,
    zenoh_fanout,
    zenoh_sessions,
)
from bench.common import (  # noqa: E402
    ArmFailedError,
    cnn_arrays,
    fit_round,
    flwr_fit_round,
    flwr_python,
    flwr_round,
    flwr_venv_problem,
    judge_rounds,
    kcfed_round,
    mark_failed,
    require_rounds,
)

HAVE_FLWR = flwr_python() is not None
needs_flwr = pytest.mark.skipif(not HAVE_FLWR, reason="flwr not installed in bench/.venv-flwr")


# -- the codec's encoder: bit for bit the frame the previous (bytearray) encoder wrote ----------
def _reference_encode(msg: Any) -> bytes:
    """The encoder before the single-join fast path: a zeroed bytearray, arrays copied in."""
    arrays: list[tuple[np.ndarray, int]] = []
    state = {"cursor": 0, "end": 0}

    def default(obj: Any) -> Any:
        if isinstance(obj, np.ndarray):
            a = obj if obj.flags.c_contiguous else np.ascontiguousarray(obj).reshape(obj.shape)
            off = state["cursor"]
            state["end"] = off + a.nbytes
            state["cursor"] = codec._align(state["end"])
            arrays.append((a, off))
            meta = msgpack.packb([a.dtype.str, list(a.shape), off, a.nbytes], use_bin_type=True)
            return msgpack.ExtType(codec.ARRAY_EXT, meta)
        if isinstance(obj, np.generic):
            return obj.item()
        raise TypeError(type(obj).__name__)

    head = msgpack.packb(msg.model_dump(mode="python"), use_bin_type=True, default=default)
    size = struct.calcsize("<4sI")
    base = codec._align(size + len(head))
    buf = bytearray(base + state["end"] if arrays else size + len(head))
    struct.pack_into("<4sI", buf, 0, codec.MAGIC, len(head))
    buf[size : size + len(head)] = head
    for a, off in arrays:
        if a.nbytes:
            buf[base + off : base + off + a.nbytes] = memoryview(a.reshape(-1)).cast("B")
    return bytes(buf)


def _task(models: dict[str, dict[str, np.ndarray]]) -> Task:
    return Task(task_id="t", server_round=1, op="fit", models=models, config={"k": 1},
                timeout_s=5.0)


RNG = np.random.default_rng(7)
CASES = {
    "cnn": {"m": cnn_arrays(256)},
    "no arrays": {},
    "zero-size first and last": {"m": {"a": np.zeros(0, np.float32),
                                       "b": RNG.standard_normal(5).astype(np.float32),
                                       "c": np.zeros((0, 3), np.float64)}},
    "only zero-size": {"m": {"a": np.zeros(0, np.float32)}},
    "0-d, odd sizes, dtypes": {"m": {"s": np.array(3.5, np.float64),
                                     "i": np.arange(7, dtype=np.int64),
                                     "h": np.ones(3, np.float16),
                                     "u": np.arange(5, dtype=np.uint8)}},
    "non-contiguous": {"m": {"t": RNG.standard_normal((6, 4)).astype(np.float32).T,
                             "s": np.arange(20, dtype=np.float32)[::3]},
                       "n": {"x": np.full((2, 2), -0.0, np.float32)}},
}


@pytest.mark.parametrize("name", list(CASES))
def test_encode_is_bit_for_bit_the_reference_frame(name: str) -> None:
    msg = _task(CASES[name])
    frame = encode(msg)
    assert frame == _reference_encode(msg)
    back = decode(frame)
    for model, arrays in CASES[name].items():
        for k, a in arrays.items():
            got = back.models[model][k]
            assert got.dtype == a.dtype and got.shape == a.shape
            assert got.tobytes() == np.ascontiguousarray(a).tobytes()
            assert not got.flags.writeable


def test_encode_reply_and_status_match_the_reference() -> None:
    reply = Reply(task_id="t", server_round=2, client_id="c", op="fit",
                  results={"m": ModelResult(num_examples=3, arrays=cnn_arrays(256, seed=3),
                                            arrays_kind="delta")})
    status = Status(server_id="s", state="running", server_round=1, num_rounds=2, num_clients=0)
    for msg in (reply, status):
        assert encode(msg) == _reference_encode(msg)


# -- the engine's finite check: the same answer as np.isfinite(a).all() ----------------------
def _finite_cases() -> list[np.ndarray]:
    out = []
    for dt in (np.float32, np.float64, np.float16):
        base = RNG.standard_normal(1000).astype(dt)
        out.append(base)
        for bad in (np.nan, np.inf, -np.inf):
            for pos in (0, 500, 999):
                a = base.copy()
                a[pos] = bad
                out.append(a)
        out.append(np.zeros(0, dt))
        out.append(np.full((3, 3), np.finfo(dt).max, dt))  # squares overflow: exact check
    both = RNG.standard_normal(10).astype(np.float32)
    both[2], both[7] = np.inf, -np.inf  # +inf and -inf: no cancellation in a sum of squares
    out.append(both)
    out.append(np.array([1 + 2j, np.inf], np.complex64))
    out.append(np.array(np.nan, np.float32))
    return out


@pytest.mark.parametrize("i", range(len(_finite_cases())))
def test_all_finite_matches_numpy(i: int) -> None:
    a = _finite_cases()[i]
    assert _all_finite(a) == bool(np.isfinite(a).all())


# -- shared memory payloads ---------------------------------------------------------------------
def test_shm_payloads_small_disabled_and_too_large_fall_back() -> None:
    small = b"x" * 100
    assert ShmPayloads().payload(small) is small
    big = bytes(SHM_MIN_BYTES + 5)
    assert ShmPayloads(False).payload(big) is big
    shm = ShmPayloads(min_bytes=1)
    first = shm.payload(b"abc" * 1000)
    if not shm.enabled:
        pytest.skip("no shared memory on this machine")
    assert isinstance(first, zenoh.ZBytes) and first.to_bytes() == b"abc" * 1000
    huge = bytearray(shm.pool_bytes + 1)
    assert shm.payload(huge) is huge and shm.fallbacks == 1


def _next_message(t: Any, timeout: float = 10.0) -> Any:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        ev = t.next_event(0.2)
        if ev is not None and ev.kind == "message":
            return ev
        if ev is not None and ev.kind == "rejected":
            raise AssertionError(ev)
    raise AssertionError("no message")


def test_large_frames_through_shared_memory_arrive_bit_for_bit() -> None:
    port = free_port()
    keys = Keys("shmtest")
    arrays = cnn_arrays(256, seed=11)  # 2.5 MB: over SHM_MIN_BYTES
    with session("router", port) as s0, session("client", port) as s1, \
            session("client", port) as s2:
        server = ZenohServerTransport(s0, keys, chunk_bytes=0)  # whole, through shm
        clients = [ZenohClientTransport(s, keys, f"c{i}") for i, s in enumerate((s1, s2))]
        try:
            time.sleep(0.5)  # subscriptions propagate
            frame = encode(_task({"m": arrays}))
            server.send_many(["c0", "c1"], frame)
            for c in clients:
                got = _next_message(c).message.models["m"]
                assert {k: v.tobytes() for k, v in got.items()} == {
                    k: v.tobytes() for k, v in arrays.items()}
            reply = Reply(task_id="t", server_round=1, client_id="c0", op="fit",
                          results={"m": ModelResult(num_examples=1, arrays=arrays,
                                                    arrays_kind="delta")})
            clients[0].send_reply(encode(reply))
            ev = _next_message(server)
            assert ev.client_id == "c0"
            assert ev.message.results["m"].arrays["fc1.weight"].tobytes() == \
                arrays["fc1.weight"].tobytes()
            assert server.shm.used >= 1 or not server.shm.enabled
        finally:
            for c in clients:
                c.close()
            server.close()


# -- the verdict on an arm: a time only when every client trained ----------------------------
def _healthy(n: int = 2, rounds: int = 3) -> list[dict[str, Any]]:
    return [fit_round(n, {}, [400] * n, [0.7] * n) for _ in range(rounds)]


def test_healthy_rounds_are_a_result() -> None:
    assert judge_rounds(_healthy(), 2) is None
    assert judge_rounds(_healthy(), 2, expected=3) is None
    row = mark_failed({"system": "kcfed", "s_per_round": 1.5, "periods": [1.5]}, None)
    assert row == {"system": "kcfed", "s_per_round": 1.5, "periods": [1.5]}


def test_rounds_with_failed_fits_are_failed_with_the_reason_and_no_time() -> None:
    rounds = _healthy()
    rounds[1] = fit_round(0, {"ModuleNotFoundError: No module named 'torch'": 2})
    rounds[2] = fit_round(0, {"ModuleNotFoundError: No module named 'torch'": 2})
    why = judge_rounds(rounds, 2)
    assert why == ("round 2: 2 failed fits (ModuleNotFoundError: No module named 'torch' 2)"
                   " (and 1 more of 3 rounds)")
    row = mark_failed({"system": "flwr-sim-2", "s_per_round": 0.4, "x_ideal": 0.04,
                       "periods": [0.4], "first_round_done_s": 3.0, "peak_pss_mb": 900}, why)
    assert row == {"system": "flwr-sim-2", "peak_pss_mb": 900, "failed": why}
    with pytest.raises(ArmFailedError, match="round 2: 2 failed fits"):
        require_rounds(rounds, 2)


@pytest.mark.parametrize(("rounds", "trains", "why"), [
    ([], True, "no round completed"),
    ([fit_round(1, {}, [400], [0.5])], True, "round 1: 1 of 2 clients replied"),
    ([fit_round(2, {"timeout": 1}, [400, 400], [0.5, 0.5])], True,
     "round 1: 1 failed fits (timeout 1)"),
    ([fit_round(2, {}, [0, 0], [0.5, 0.5])], True, "round 1: the clients reported 0 examples"),
    ([fit_round(2, {}, [400, 400], [0.5, None])], True,
     "round 1: 1 of 2 clients reported no training loss"),
    ([fit_round(2, {}, [400, 400], [math.nan, 0.5])], True,
     "round 1: 1 of 2 clients reported no training loss"),
    ([fit_round(2, {}, [400, 400])], True, "round 1: 2 of 2 clients reported no training loss"),
])
def test_rounds_whose_clients_did_not_train_are_failed(rounds: list[dict[str, Any]],
                                                       trains: bool, why: str) -> None:
    assert judge_rounds(rounds, 2, trains) == why


def test_echo_rounds_need_no_loss_but_every_reply_and_all_rounds() -> None:
    echo = [fit_round(2, {}, [10, 10]) for _ in range(3)]
    assert judge_rounds(echo, 2, trains=False) is None
    assert judge_rounds(echo, 2, trains=True) is not None
    assert judge_rounds(echo, 2, trains=False, expected=4) == "3 of 4 rounds completed"


def test_round_records_of_each_system_become_verdict_rounds() -> None:
    rec = {"event": "round", "failures": {"client_error": 1, "timeout": 0},
           "fit_clients": {"a": {"num_examples": 400, "train_loss": 0.6, "loss": None}}}
    assert kcfed_round(rec) == fit_round(1, {"client_error": 1}, [400], [0.6])

    class Msg:
        def __init__(self, error: str | None = None, n: int = 0) -> None:
            self.error = type("E", (), {"reason": error})() if error else None
            self.content = {"metrics": {"num-examples": n, "train_loss": 0.4}}

        def has_error(self) -> bool:
            return self.error is not None

    got = flwr_round([Msg(n=400), Msg("Traceback ...\nModuleNotFoundError: No module named "
                                      "'torch'")])
    assert got == fit_round(1, {"ModuleNotFoundError: No module named 'torch'": 1}, [400], [0.4])
    assert judge_rounds([got], 2).startswith("round 1: 1 failed fits (ModuleNotFoundError")

    class FitRes:
        num_examples = 10

    assert flwr_fit_round([(None, FitRes())], [RuntimeError("x")]) == fit_round(
        1, {"RuntimeError": 1}, [10])


def test_the_tables_show_a_failed_arm_as_failed() -> None:
    doc = {"machine": "m", "rows": [
        {"system": "seq", "clients": 2, "s_per_round": 2.0, "x_ideal": 1.0, "peak_pss_mb": 1},
        {"system": "flwr-sim-2", "clients": 2, "failed": "round 1: 2 failed fits (x 2)"}]}
    text = tables.render(doc)
    assert "| flwr-sim-2 | FAILED: round 1: 2 failed fits (x 2) |" in text
    assert "| seq | 2.00 |" in text


def test_a_flower_venv_without_torch_or_kcfed_is_refused_with_the_reason(tmp_path: Path) -> None:
    assert "does not exist" in str(flwr_venv_problem(tmp_path / "bin" / "python"))
    # what --setup-flwr made before: a --system-site-packages venv of the base interpreter,
    # which has neither this environment's torch nor kcfed
    subprocess.run([sys.executable, "-m", "venv", "--system-site-packages", "--without-pip",
                    str(tmp_path / "v")], check=True, timeout=60)
    why = str(flwr_venv_problem(tmp_path / "v" / "bin" / "python"))
    assert " lacks " in why and "kcfed" in why and "flwr" in why, why


# -- the benchmarks themselves, tiny ------------------------------------------------------------
def _ok(rows: list[dict[str, Any]], key: str) -> None:
    assert rows
    for r in rows:
        assert not r.get("failed") and not r.get("error"), r
        assert math.isfinite(r[key]) and r[key] > 0, r


def test_codec_bench_runs() -> None:
    res = bench_codec.main(["--sizes", "cnn", "--repeats", "2", "--no-flwr"])
    _ok(res["rows"], "encode")
    assert res["rows"][0]["frame_bytes"] >= res["rows"][0]["nbytes"]


def test_aggregate_bench_runs_and_both_ways_agree_bit_for_bit() -> None:
    res = bench_aggregate.main(["--clients", "3", "--sizes", "cnn", "--repeats", "1"])
    (row,) = res["rows"]
    assert row["bit_identical"] is True and row["plain_s"] > 0 and row["blocked_s"] > 0


@pytest.mark.slow
def test_round_overhead_bench_runs(tmp_path: Path) -> None:
    res = round_overhead.main(["--clients", "2", "--sizes", "cnn", "--rounds", "2",
                               "--systems", "kcfed,tcp", "--json", str(tmp_path / "r.json")])
    _ok(res["rows"], "median_s")
    assert {r["system"] for r in res["rows"]} == {"kcfed", "tcp"}
    assert all(len(r["periods"]) == 2 for r in res["rows"])


@pytest.mark.slow
def test_round_timeline_bench_runs(tmp_path: Path) -> None:
    res = round_timeline.main(["--clients", "2", "--hidden", "16", "--rounds", "5",
                               "--json", str(tmp_path / "t.json")])
    s = res["summary"]
    assert len(res["rounds"]) == 3 and (tmp_path / "t.json").exists()
    # ordered within a round; a loaded machine can make one round's last reply later than
    # the median period, so that is not asserted
    assert 0 < s["first_reply_ms"] <= s["last_reply_ms"] and s["period_ms"] > 0
    assert s["accumulate_busy_ms"] > 0 and s["user_ms"] > 0 and s["system_ms"] >= 0


@needs_flwr
@pytest.mark.slow
def test_round_overhead_bench_runs_flower() -> None:
    res = round_overhead.main(["--clients", "2", "--sizes", "cnn", "--rounds", "1",
                               "--deploy-rounds", "1", "--systems", "flwr-grpc,flwr-deploy"])
    _ok(res["rows"], "median_s")


@pytest.mark.slow
def test_scale_bench_runs() -> None:
    # an 80 kB model and a 10 kB budget of replies in flight: one upload at a time
    res = scale.main(["--clients", "2,12", "--hosts", "2", "--rounds", "1", "--size", "20000",
                      "--max-inflight-mb", "0.01"])
    _ok(res["rows"], "s_per_round")
    assert [r["clients"] for r in res["rows"]] == [2, 12]
    assert [r["held_replies_per_round"] for r in res["rows"]] == [[1, 1], [11, 11]]
    assert all(r["server_joined_anon_mb"] > 0 for r in res["rows"])
    assert all(len(r["server_anon_after_rounds_mb"]) == 2 for r in res["rows"])
    assert all(0 < r["server_anon_after_rounds_mb"][-1] <= r["server_peak_anon_mb"] + 1
               for r in res["rows"])


@pytest.mark.slow
def test_scale_bench_runs_through_a_router() -> None:
    res = scale.main(["--clients", "3", "--hosts", "2", "--rounds", "1", "--size", "20000",
                      "--router", "--trace-heap", "5"])
    _ok(res["rows"], "s_per_round")
    (row,) = res["rows"]
    assert row["router"] and row["router_peak_anon_mb"] > 0
    heap = row["heap"]  # the server's Python heap, traced from its start to the last round
    assert set(heap["traced_mb"]) == {"start", "joined", "end"}
    assert heap["traced_peak_mb"] >= heap["traced_mb"]["end"] > heap["traced_mb"]["start"]
    assert len(heap["top_growth"]) == 5 and all(g["where"] for g in heap["top_growth"])
    # the 80 kB model the server starts from is among what it holds at the end
    assert any(g["kb"] >= 78 for g in heap["top_growth"]), heap["top_growth"]


def _netns_problem() -> str | None:
    from kcfed.launch.netns import unavailable

    return unavailable()


@pytest.mark.slow
def test_wan_bench_runs_across_shaped_links(tmp_path: Path) -> None:
    if (why := _netns_problem()) is not None:
        pytest.skip(why)
    res = wan.main(["--sites", "1x2", "--rates", "50", "--sizes", "cnn", "--rounds", "1",
                    "--systems", "kcfed", "--codecs", "int8", "--json", str(tmp_path / "w.json")])
    _ok(res["rows"], "median_s")
    plain, int8 = res["rows"]
    assert (plain["system"], int8["system"]) == ("kcfed", "kcfed-int8")
    up = [sum(v["up"] for v in r["uplink_mb_per_round"].values()) for r in (plain, int8)]
    assert up[0] > 2 * 2.5 * 0.9  # two clients' deltas went over the shaped uplink
    assert up[1] < up[0] / 2  # int8 deltas: about a quarter
    assert all(r["floor_s"] > 0 for r in res["rows"])


@pytest.mark.slow
def test_zenoh_fanout_bench_runs(tmp_path: Path) -> None:
    if (why := _netns_problem()) is not None:
        pytest.skip(why)
    res = zenoh_fanout.main(["--sites", "1x2", "--rate", "50", "--sizes", "cnn", "--patterns",
                             "site,chunks,broadcast", "--configs", "default", "--reps", "1",
                             "--json", str(tmp_path / "f.json")])
    rows = res["rows"]
    assert {r["pattern"] for r in rows} == {"site", "chunks", "broadcast"}
    assert all(r["median_s"] > 0 and r["floor_s"] > 0 for r in rows)


@pytest.mark.slow
def test_zenoh_sessions_bench_runs(tmp_path: Path) -> None:
    res = zenoh_sessions.main(["--clients", "3", "--size", "70000", "--par", "2",
                               "--json", str(tmp_path / "z.json")])
    (row,) = res["rows"]
    assert row["sessions"] == 3 and (tmp_path / "z.json").exists()
    assert row["anon_after_mb"] >= row["anon_before_mb"] > 0


@pytest.mark.slow
def test_zenoh_sessions_bench_runs_behind_a_router() -> None:
    # the server-like session as a client of a router (a child process) that holds the sessions
    res = zenoh_sessions.main(["--clients", "3", "--size", "2000", "--par", "2",
                               "--behind-router", "--task-put", "--no-liveliness"])
    (row,) = res["rows"]
    assert row["behind_router"] and row["task_put"] and not row["liveliness"]
    assert row["sessions"] == 3 and row["anon_after_mb"] > 0


@pytest.mark.slow
def test_train_bench_runs(tmp_path: Path) -> None:
    res = train.main(["--clients", "2", "--rounds", "1", "--repeats", "1", "--runs-per-state",
                      "4", "--train-runs", "2", "--systems",
                      "throughput,seq,seq-tuned,seq-2,kcfed,kcfed-warm,kcfed-all,kcfed-mp",
                      "--data", str(tmp_path / "data")])
    rows = {r["system"]: r for r in res["rows"]}
    assert not any(r.get("failed") for r in rows.values()), rows
    assert rows["throughput"]["images_per_s"] > 0
    assert rows["seq"]["s_per_round"] > 0 and rows["kcfed"]["s_per_round"] > 0
    assert rows["kcfed"]["ready_s"] is not None and rows["kcfed"]["peak_pss_mb"] > 0
    assert rows["kcfed-mp"]["max_parallel"] == (os.cpu_count() or 1)
    assert rows["kcfed-mp"]["s_per_round"] > 0
    for arm in ("seq-tuned", "seq-2", "kcfed-warm", "kcfed-all"):
        assert rows[arm]["s_per_round"] > 0, arm
    assert rows["kcfed-warm"]["ready_s"] is not None
    seq = min(rows["seq"]["s_per_round"], rows["seq-tuned"]["s_per_round"])
    ideal = seq / (os.cpu_count() or 1)
    assert all(r["ideal_s"] == ideal for r in rows.values() if "s_per_round" in r)


@needs_flwr
@pytest.mark.slow
def test_train_bench_runs_flower(tmp_path: Path) -> None:
    res = train.main(["--clients", "2", "--rounds", "1", "--runs-per-state", "4",
                      "--train-runs", "2", "--systems", "flwr-sim-2",
                      "--data", str(tmp_path / "data")])
    _ok(res["rows"], "s_per_round")
