"""Update compression: codecs' error bounds, error feedback, top-k, the server's checks and
decompression, the bytes recorded per round (pure numpy and the in-memory transport)."""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np
import pytest
from conftest import read_metrics

from kcfed.atomic import read_npz
from kcfed.client import NumPyClient, handle_task
from kcfed.client.runtime import HeldReplies, answer_task
from kcfed.launch import Federation
from kcfed.protocol import ModelResult, Reply, Task, decode, encode
from kcfed.protocol.compress import (
    Codec,
    CompressionError,
    ErrorFeedback,
    Packed,
    decode_array,
    encode_array,
    parse_codec,
    wire_nbytes,
)
from kcfed.server import MemoryTransport, RoundEngine
from kcfed.server.checks import Pending, check_reply
from kcfed.server.records import RoundRecord, parse_record
from kcfed.server.strategy.base import ClientRes, Failure, Strategy, TaskIns

INT8, FP16, TOPK = parse_codec("int8"), parse_codec("fp16"), parse_codec("topk:0.1")


def _roundtrip(codec: Codec, v: np.ndarray) -> np.ndarray:
    return decode_array(codec, encode_array(codec, v), v.shape, v.dtype.str)


def test_codec_specs_parse_to_one_canonical_text_and_bad_ones_say_what_is_allowed() -> None:
    assert [parse_codec(s).spec for s in ("none", "", "FP16", "int8", "topk", "topk:0.05")] == [
        "none", "none", "fp16", "int8", "topk:0.01", "topk:0.05"]
    assert not parse_codec("none").active and parse_codec("topk:1").active
    for bad in ("zstd", "topk:0", "topk:1.5", "topk:x", "int4"):
        with pytest.raises(CompressionError, match="topk:"):
            parse_codec(bad)


@pytest.mark.parametrize("scale", [1e-6, 1e-2, 1.0, 300.0])
def test_fp16_and_int8_round_trips_stay_within_the_documented_bounds(scale: float) -> None:
    rng = np.random.default_rng(1)
    for shape in [(1000,), (17, 33), (3, 4, 5, 6)]:
        v = (rng.standard_normal(shape) * scale).astype(np.float32)
        err16 = np.abs(_roundtrip(FP16, v).astype(np.float64) - v)
        assert np.all(err16 <= 2.0**-11 * np.abs(v) + 2.0**-25)
        p = encode_array(INT8, v)
        assert p.data.dtype == np.int8 and p.data.shape == shape
        assert p.scale == pytest.approx(float(np.abs(v).max()) / 127)
        err8 = np.abs(_roundtrip(INT8, v).astype(np.float64) - v)
        bound = float(np.abs(v).max()) / 254
        assert err8.max() <= bound * (1 + 1e-5)
        assert err8.max() > bound / 10  # it does quantise: 127 levels, not float32
    zero = np.zeros((4, 4), np.float32)
    assert encode_array(INT8, zero).scale == 0.0 and not _roundtrip(INT8, zero).any()


def test_a_bad_compress_flag_is_a_one_line_error() -> None:
    from typer.testing import CliRunner

    from kcfed.server.cli import app

    r = CliRunner().invoke(app, ["--compress", "topk:2"])
    assert r.exit_code == 2 and "error: --compress: topk:2: the fraction kept" in r.output
    assert "Traceback" not in r.output


def test_fp16_refuses_a_delta_beyond_its_range() -> None:
    with pytest.raises(CompressionError, match="float16's range"):
        encode_array(FP16, np.array([1.0, 7e4], np.float32))


def test_top_k_keeps_exactly_the_k_largest_magnitudes() -> None:
    rng = np.random.default_rng(2)
    v = rng.standard_normal((40, 25)).astype(np.float32)  # 1000 distinct magnitudes
    p = encode_array(TOPK, v)
    k = math.ceil(0.1 * v.size)
    assert p.indices is not None and p.indices.dtype == np.int32 and p.indices.shape == (k,)
    assert np.all(np.diff(p.indices) > 0)
    want = np.sort(np.argsort(-np.abs(v).reshape(-1))[:k])
    np.testing.assert_array_equal(p.indices, want)
    np.testing.assert_array_equal(p.data, v.reshape(-1)[want])
    out = _roundtrip(TOPK, v)
    assert out.shape == v.shape and np.count_nonzero(out) == k
    np.testing.assert_array_equal(out.reshape(-1)[want], v.reshape(-1)[want])
    assert p.nbytes == wire_nbytes(TOPK, v.shape, "<f4") == 8 * k
    assert parse_codec("topk:1e-9").k(10) == 1 and parse_codec("topk:1").k(10) == 10


def test_wire_bytes_per_codec() -> None:
    v = np.ones((10, 10), np.float32)
    for codec in (FP16, INT8, TOPK, parse_codec("none")):
        assert encode_array(codec, v).nbytes == wire_nbytes(codec, v.shape, "<f4")
    assert wire_nbytes(INT8, (10,), "<i8") == 80  # not a float array: sent as it is


def _sums(codec: Codec, deltas: Sequence[np.ndarray], feedback: bool):
    """For each step: (true sum - received sum), the residual, the largest |delta + residual|."""
    ef = ErrorFeedback()
    true = np.zeros(deltas[0].shape, np.float64)
    got = np.zeros_like(true)
    out = []
    for d in deltas:
        true += d
        if feedback:
            p = ef.compress(codec, "m", "w", d.copy())
            v_max = float(np.abs(d.astype(np.float64) + (true - got - d)).max())
        else:
            p = encode_array(codec, d.copy())
            v_max = float(np.abs(d).max())
        got += decode_array(codec, p, d.shape, d.dtype.str)
        out.append((true - got, ef.residual("m", "w"), v_max))
    return out


def test_int8_error_feedback_keeps_the_sum_within_one_rounds_error() -> None:
    # a small common drift next to one large value: nearest rounding alone drops the drift
    # every round (0.001 / (1/127) rounds to 0), so without feedback the error grows with K
    rng = np.random.default_rng(3)
    deltas = []
    for _ in range(300):
        d = (0.001 + 0.0002 * rng.standard_normal(500)).astype(np.float32)
        d[0] = 1.0
        deltas.append(d)
    with_ef = _sums(INT8, deltas, feedback=True)
    for gap, residual, v_max in with_ef:
        assert np.abs(gap).max() <= v_max / 254 * (1 + 1e-3) + 1e-5  # bounded at every K
        np.testing.assert_allclose(gap, residual, atol=1e-5)  # what is missing is kept
    without = _sums(INT8, deltas, feedback=False)
    assert np.abs(without[-1][0]).max() > 0.2  # ~300 x 0.001: it grew with K
    assert np.abs(without[-1][0]).max() > 20 * np.abs(with_ef[-1][0]).max()


def test_top_k_error_feedback_residual_stays_below_its_contraction_bound() -> None:
    rng = np.random.default_rng(4)
    deltas = [(0.01 + 0.001 * rng.standard_normal(1000)).astype(np.float32) for _ in range(300)]
    q = math.sqrt(1 - 100 / 1000)  # top-k keeps at least k/n of the squared norm
    bound = q / (1 - q) * max(float(np.linalg.norm(d)) for d in deltas)
    with_ef = _sums(TOPK, deltas, feedback=True)
    for gap, residual, _ in with_ef:
        assert np.linalg.norm(gap) <= bound
        np.testing.assert_allclose(gap, residual, atol=1e-4)
    without = _sums(TOPK, deltas, feedback=False)
    assert np.linalg.norm(without[-1][0]) > 5 * bound  # the dropped 90% piles up


def test_error_feedback_is_per_model_and_array_and_drops_a_mismatched_or_nonfinite_one() -> None:
    ef = ErrorFeedback()
    d = np.full(10, 0.001, np.float32)
    d[0] = 1.0
    ef.compress(INT8, "m", "w", d.copy())
    ef.compress(INT8, "m2", "w", d.copy())
    assert len(ef) == 2 and ef.residual("m", "w") is not ef.residual("m2", "w")
    ef.compress(INT8, "m", "w", np.ones(3, np.float32))  # another shape: starts afresh
    assert ef.residual("m", "w").shape == (3,)  # type: ignore[union-attr]
    bad = np.ones(3, np.float32)
    bad[1] = np.nan
    p = ef.compress(INT8, "m", "w", bad)
    assert p.scale is not None and math.isnan(p.scale) and ef.residual("m", "w") is None


# -- the client: compressing its reply ---------------------------------------------------------

class Stepper(NumPyClient):
    def __init__(self, step: np.ndarray | float = 0.5) -> None:
        self.step = step

    def get_parameters(self, config):
        return {"w": np.zeros((3, 4), np.float32), "count": np.zeros(2, np.int64)}

    def fit(self, parameters, config):
        return ({"w": parameters["w"] + self.step, "count": parameters["count"] + 1}, 5, {})

    def evaluate(self, parameters, config):
        return 0.0, 5, {}


def _fit_task(compress: str = "", tid: str = "t1", rnd: int = 1) -> Task:
    return Task(task_id=tid, server_round=rnd, op="fit", timeout_s=10, compress=compress,
                models={"global": Stepper().get_parameters({})})


def test_the_client_compresses_float_deltas_and_sends_other_arrays_as_they_are() -> None:
    step = np.linspace(-1, 1, 12, dtype=np.float32).reshape(3, 4)
    r = handle_task(Stepper(step), _fit_task("int8"), "me").results["global"]
    assert r.compression == "int8" and set(r.scales) == {"w"} and not r.indices
    assert r.arrays["w"].dtype == np.int8 and r.arrays["w"].shape == (3, 4)
    np.testing.assert_array_equal(r.arrays["count"], [1, 1])
    # the frame built by answer_task (copied into the reserved frame) decodes to the same
    frame = decode(answer_task(Stepper(step), _fit_task("int8"), "me"))
    got = frame.results["global"]
    assert got.scales == r.scales
    np.testing.assert_array_equal(got.arrays["w"], r.arrays["w"])
    top = handle_task(Stepper(step), _fit_task("topk:0.25"), "me").results["global"]
    assert top.indices["w"].size == 3 and {0, 11} <= set(top.indices["w"].tolist())
    uncompressed = handle_task(Stepper(step), _fit_task(), "me").results["global"]
    assert uncompressed.compression == "" and uncompressed.arrays["w"].dtype == np.float32


def test_a_client_asked_for_a_codec_it_does_not_know_fails_the_task_with_a_clear_error() -> None:
    r = handle_task(Stepper(), _fit_task("zstd:9"), "me")
    assert r.status == "error" and not r.results
    assert "cannot send its delta as 'zstd:9'" in r.error and "unknown compression" in r.error
    big = handle_task(Stepper(1e5), _fit_task("fp16"), "me")
    assert big.status == "error" and "float16" in big.error


def test_the_client_loop_keeps_error_feedback_across_tasks() -> None:
    held = HeldReplies()
    step = np.full((3, 4), 0.001, np.float32)
    step[0, 0] = 1.0
    for rnd in (1, 2):
        held.answer(Stepper(step), _fit_task("int8", f"t{rnd}", rnd), "me")
    r = held.feedback.residual("global", "w")
    assert r is not None and abs(float(r[1, 1]) - 0.002) < 1e-4  # two rounds' drift, unsent


# -- the server: checks, decompression, records ------------------------------------------------

def _pending(codec: Codec, op: str = "fit") -> Pending:
    return Pending("t1", "me", op, 1, {"global": {"w": ((3, 4), "<f4"), "count": ((2,), "<i8")}},
                   codec)


def _with(reply: Reply, **update) -> Reply:
    r = reply.results["global"]
    return reply.model_copy(update={"results": {"global": r.model_copy(update=update)}})


def test_valid_compressed_replies_pass_and_bad_ones_are_refused_with_a_reason() -> None:
    good8 = handle_task(Stepper(np.arange(12, dtype=np.float32).reshape(3, 4)),
                        _fit_task("int8"), "me")
    goodk = handle_task(Stepper(), _fit_task("topk:0.25"), "me")
    assert check_reply(good8, _pending(INT8)) is None
    assert check_reply(goodk, _pending(parse_codec("topk:0.25"))) is None
    r8 = good8.results["global"]
    rk = goodk.results["global"]
    q = r8.arrays["w"]
    cases = [
        (good8, _pending(parse_codec("none")), "compression"),  # the federation sends none
        (good8, _pending(FP16), "compression"),
        (_with(good8, arrays={**r8.arrays, "w": q.astype(np.float32)}), _pending(INT8), "dtype"),
        (_with(good8, arrays={**r8.arrays, "w": q.reshape(4, 3)}), _pending(INT8), "shape"),
        (_with(good8, arrays={**r8.arrays, "count": np.zeros(3, np.int64)}), _pending(INT8),
         "shape"),
        (_with(good8, scales={"w": float("nan")}), _pending(INT8), "scale"),
        (_with(good8, scales={"w": float("inf")}), _pending(INT8), "scale"),
        (_with(good8, scales={"w": -1.0}), _pending(INT8), "scale"),
        (_with(good8, scales={"w": 1e300}), _pending(INT8), "scale"),
        (_with(good8, scales={}), _pending(INT8), "scale"),
        (_with(good8, scales={**r8.scales, "other": 1.0}), _pending(INT8), "compression"),
        (_with(good8, scales={**r8.scales, "count": 1.0}), _pending(INT8), "compression"),
        (_with(good8, arrays={**r8.arrays, "w": np.full((3, 4), -128, np.int8)}),
         _pending(INT8), "compression"),
        (_with(goodk, indices={"w": np.array([0, 5, 12], np.int32)}),
         _pending(parse_codec("topk:0.25")), "indices"),  # 12 is out of range for 12 values
        (_with(goodk, indices={"w": np.array([-1, 5, 6], np.int32)}),
         _pending(parse_codec("topk:0.25")), "indices"),
        (_with(goodk, indices={"w": np.array([5, 5, 6], np.int32)}),
         _pending(parse_codec("topk:0.25")), "indices"),  # a repeat would count twice
        (_with(goodk, indices={"w": np.array([0, 1], np.int32)}),
         _pending(parse_codec("topk:0.25")), "indices"),
        (_with(goodk, indices={"w": np.array([0, 1, 2], np.int64)}),
         _pending(parse_codec("topk:0.25")), "indices"),
        (_with(goodk, indices={}), _pending(parse_codec("topk:0.25")), "indices"),
        (_with(goodk, arrays={**rk.arrays, "w": rk.arrays["w"].astype(np.float16)}),
         _pending(parse_codec("topk:0.25")), "dtype"),
        (goodk, _pending(parse_codec("topk:0.5")), "compression"),
    ]
    for reply, pending, reason in cases:
        got = check_reply(reply, pending)
        assert got is not None and got[0] == reason, (reason, got)
    ev = Reply(task_id="t1", server_round=1, client_id="me", op="evaluate",
               results={"global": ModelResult(num_examples=1, loss=0.0, scales={"w": 1.0})})
    assert check_reply(ev, _pending(INT8, "evaluate"))[0] == "compression"  # type: ignore[index]


class Recorder(Strategy):
    """Sends a (3, 4) float32 and a (2,) int64 array; keeps what each fit result held."""

    name = "recorder"

    def __init__(self) -> None:
        self.model = Stepper().get_parameters({})
        self.seen: list[ClientRes] = []
        self.failures: list[Failure] = []

    def initialize_parameters(self):
        return {"global": self.model}

    def configure_fit(self, server_round, clients):
        return [TaskIns("fit", tuple(clients), {"global": self.model})]

    def aggregate_fit(self, server_round, results, failures):
        self.seen += results
        self.failures += failures
        return {}

    def global_models(self):
        return {"global": self.model}


def _compressing(client: NumPyClient, cid: str) -> Callable[[Task], Reply]:
    """A client's handler with error feedback kept across its tasks, as its task loop does."""
    feedback = ErrorFeedback()
    return lambda task: handle_task(client, task, cid, feedback)


def _nan_scale(task: Task) -> Reply:
    """A peer that bypasses the client runtime and sends a NaN int8 scale."""
    return _with(handle_task(Stepper(), task, "bad"), scales={"w": float("nan")})


def test_the_engine_gives_the_strategy_float_deltas_and_records_the_bytes(tmp_path: Path) -> None:
    step = np.linspace(-1, 1, 12, dtype=np.float32).reshape(3, 4)
    t = MemoryTransport()
    for cid in ("a", "b"):
        t.add_client(cid, _compressing(Stepper(step), cid))
    t.add_client("bad", _nan_scale)
    strat = Recorder()
    records: list[dict] = []
    eng = RoundEngine(strat, t, num_rounds=2, min_clients=3, round_timeout=0.5,
                      join_timeout=0.5, compress="int8", on_record=records.append)
    eng.run()
    assert {r.client_id for r in strat.seen} == {"a", "b"} and len(strat.seen) == 4
    for r in strat.seen:
        assert r.arrays["w"].dtype == np.float32 and r.arrays["w"].shape == (3, 4)
        assert r.arrays["count"].dtype == np.int64
    for cid in ("a", "b"):
        first, second = (r.arrays["w"] for r in strat.seen if r.client_id == cid)
        np.testing.assert_allclose(first, step, atol=1 / 254 + 1e-6)  # max|step| = 1
        assert np.abs(first - step).max() > 1e-3  # it was quantised
        # with error feedback the second is off by both rounds' errors, their sum by one
        np.testing.assert_allclose(first + second, 2 * step, atol=1.01 / 254 + 1e-6)
    assert [f.reason for f in strat.failures] == ["scale", "scale"]  # refused, counted, no crash
    rounds = [r for r in records if r["event"] == "round"]
    assert all(r["failures"] == {"scale": 1} for r in rounds)
    # per reply: 12 int8 values and a 4-byte scale, the int64 pair as it is (16 bytes)
    want = {"codec": "int8", "replies": 2, "bytes": 2 * (12 + 4 + 16),
            "dense_bytes": 2 * (48 + 16), "ratio": round(128 / 64, 3)}
    assert [r["compression"] for r in rounds] == [want, want]
    assert eng.codec.spec == "int8"


def test_fit_tasks_name_the_codec_and_other_tasks_do_not() -> None:
    t = MemoryTransport()
    tasks: list[Task] = []

    def client(task: Task) -> Reply:
        tasks.append(task)
        return handle_task(Stepper(), task, "a")

    t.add_client("a", client)
    eng = RoundEngine(Recorder(), t, num_rounds=1, round_timeout=0.5, join_timeout=0.5,
                      compress="topk:0.5")
    eng.run()
    assert [(x.op, x.compress) for x in tasks] == [("fit", "topk:0.5")]
    with pytest.raises(ValueError, match="unknown compression"):
        RoundEngine(Recorder(), t, num_rounds=1, compress="gzip")


def test_round_records_without_compression_still_read() -> None:
    old = {"event": "round", "round": 3, "failures": {}, "run_id": "r"}
    rec = parse_record(old)
    assert isinstance(rec, RoundRecord) and rec.compression == {}
    assert "compression" not in rec.to_json()  # written back as it was
    assert RoundRecord(round=1, compression={"codec": "fp16"}).to_json()["compression"] == {
        "codec": "fp16"}


def test_the_uncompressed_federation_records_float_bytes_with_ratio_one() -> None:
    t = MemoryTransport()
    t.add_client("a", lambda task: handle_task(Stepper(), task, "a"))
    records: list[dict] = []
    RoundEngine(Recorder(), t, num_rounds=1, round_timeout=0.5, join_timeout=0.5,
                on_record=records.append).run()
    (rnd,) = [r for r in records if r["event"] == "round"]
    assert rnd["compression"] == {"codec": "none", "replies": 1, "bytes": 64,
                                  "dense_bytes": 64, "ratio": 1.0}


def test_a_compressed_reply_survives_the_codec_bit_for_bit() -> None:
    step = np.linspace(-1, 1, 12, dtype=np.float32).reshape(3, 4)
    r = handle_task(Stepper(step), _fit_task("topk:0.5"), "me")
    back = decode(encode(r))
    a, b = r.results["global"], back.results["global"]
    assert a.compression == b.compression and a.scales == b.scales
    np.testing.assert_array_equal(a.indices["w"], b.indices["w"])
    p = Packed(b.arrays["w"], None, b.indices["w"])
    np.testing.assert_array_equal(decode_array(parse_codec("topk:0.5"), p, (3, 4), "<f4"),
                                  np.where(np.abs(step) >= np.sort(np.abs(step).ravel())[6],
                                           step, 0))


# -- over zenoh ------------------------------------------------------------------------------

def _ramp_run(fed: Federation, state: Path, compress: str) -> np.ndarray:
    fed.start_server(strategy="fedavg", rounds=3, min_clients=2, state=state,
                     round_timeout=60, join_timeout=60,
                     extra=["--compress", compress, "--strategy-arg", "evaluate_every=0"])
    for name, scale in (("a", "1"), ("b", "3")):
        fed.start_client(name, app="compress_apps:make_client",
                         extra=["--app-arg", f"scale={scale}"])
    assert fed.wait_server(timeout=120) == 0
    assert fed.wait_clients(timeout=30) == {"a": 0, "b": 0}
    return read_npz(state / "global_model.npz")["global/w"]


@pytest.mark.slow
def test_int8_federation_over_zenoh_ends_close_to_the_float32_one(
    fed: Federation, tmp_path: Path,
) -> None:
    # the clients move w halfway to scale * linspace(-1, 2) (scales 1 and 3: |target| <= 6);
    # float32 FedAvg gives w = mean target * (1 - 2**-3) after 3 rounds. With int8 and error
    # feedback, each round's averaged delta is off by at most 2 max|v| / 254 (this round's and
    # the last round's residual), |v| <= 3.1 here, and w's error halves each later round: the
    # three rounds' sum, 3 * 2 * 3.1 / 254, bounds the gap
    w32 = _ramp_run(fed, tmp_path / "f32", "none")
    with Federation(tmp_path / "int8", env=fed.env) as fed8:
        w8 = _ramp_run(fed8, tmp_path / "s8", "int8")
    mean_target = 2.0 * np.linspace(-1.0, 2.0, 1000)
    np.testing.assert_allclose(w32, mean_target * (1 - 2.0**-3), atol=1e-5)
    gap = float(np.abs(w8 - w32).max())
    assert 0 < gap <= 3 * 2 * 3.1 / 254, gap
    rounds = [r for r in read_metrics(tmp_path / "s8") if r["event"] == "round"]
    assert [r["failures"] for r in rounds] == [{}, {}, {}]
    assert [r["compression"] for r in rounds] == [
        {"codec": "int8", "replies": 2, "bytes": 2 * 1004, "dense_bytes": 2 * 4000,
         "ratio": round(8000 / 2008, 3)}] * 3
    plain = [r for r in read_metrics(tmp_path / "f32") if r["event"] == "round"]
    assert plain[0]["compression"]["ratio"] == 1.0


def test_random_compressed_payloads_are_refused_with_a_reason_or_decode_to_the_sent_form() -> None:
    # the server's checks then decompression on 600 mangled replies: never an exception, and
    # what passes decodes to float arrays of the sent shapes and dtypes
    from kcfed.protocol.compress import decode_result, split

    rng = np.random.default_rng(7)
    reasons = {"compression", "shape", "dtype", "scale", "indices", "nonfinite", "names"}
    dtypes = [np.int8, np.int32, np.int64, np.float16, np.float32, np.float64, np.uint8]
    seen: set[str] = set()
    for i in range(600):
        spec = ["int8", "fp16", "topk:0.25", "none"][i % 4]
        codec = parse_codec(spec)
        good = handle_task(Stepper(rng.standard_normal((3, 4)).astype(np.float32)),
                           _fit_task("" if spec == "none" else spec), "me")
        r = good.results["global"]
        arrays, scales, indices = dict(r.arrays), dict(r.scales), dict(r.indices)
        name = ["w", "count", "zz"][int(rng.integers(3))]
        what = int(rng.integers(5))
        if what == 0:
            arrays[name] = rng.integers(-200, 200, int(rng.integers(0, 14))).astype(
                dtypes[int(rng.integers(len(dtypes)))])
        elif what == 1:
            scales[name] = float(rng.choice([np.nan, np.inf, -1.0, 0.0, 1e39, 0.5]))
        elif what == 2:
            indices[name] = rng.integers(-3, 15, int(rng.integers(0, 5))).astype(
                [np.int32, np.int64][int(rng.integers(2))])
        elif what == 3:
            arrays.pop(name, None)
        reply = _with(good, arrays=arrays, scales=scales, indices=indices)
        pending = _pending(codec)
        problem = check_reply(reply, pending)
        if problem is not None:
            assert problem[0] in reasons, problem
            seen.add(problem[0])
            continue
        res = reply.results["global"]
        out = decode_result(codec, split(res.arrays, res.scales, res.indices),
                            pending.sent["global"])
        for n, (shape, dtype) in pending.sent["global"].items():
            assert out[n].shape == shape and out[n].dtype.str == dtype
            assert np.isfinite(out[n]).all()
    assert {"compression", "shape", "dtype", "scale", "indices", "names"} <= seen


def test_a_compressed_reply_is_built_in_the_buffer_the_transport_gives() -> None:
    given: list[memoryview] = []

    def into(n: int) -> memoryview:
        given.append(memoryview(bytearray(n)))
        return given[-1]

    step = np.linspace(-1, 1, 12, dtype=np.float32).reshape(3, 4)
    frame = answer_task(Stepper(step), _fit_task("topk:0.5"), "me", into)
    assert frame is given[0]
    want = handle_task(Stepper(step), _fit_task("topk:0.5"), "me")
    got = decode(bytes(frame))
    np.testing.assert_array_equal(got.results["global"].indices["w"],
                                  want.results["global"].indices["w"])
    np.testing.assert_array_equal(got.results["global"].arrays["w"],
                                  want.results["global"].arrays["w"])


def test_the_budget_of_replies_in_flight_counts_a_fit_reply_in_the_federation_codec() -> None:
    model = {"global": Stepper().get_parameters({})}  # 12 float32 values, 2 int64
    sizes = {}
    for spec in ("none", "fp16", "int8", "topk:0.25"):
        eng = RoundEngine(Recorder(), MemoryTransport(), num_rounds=1, compress=spec)
        sizes[spec] = eng._group(1, TaskIns("fit", ("a",), model)).reply_bytes
        assert eng._group(1, TaskIns("evaluate", ("a",), model)).msg.compress == ""
    assert sizes == {"none": 48 + 16, "fp16": 24 + 16, "int8": 12 + 4 + 16,
                     "topk:0.25": 8 * 3 + 16}
