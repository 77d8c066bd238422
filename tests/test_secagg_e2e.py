"""Secure aggregation over zenoh with 8 client processes (slow): the secure mean equals the plain
weighted mean within the quantisation bound; a spy on every reply key sees no arrays in the fit
replies and masked vectors uncorrelated with the true deltas; 2 clients SIGKILLed after stage 1
are recovered through the shares; with too many gone the round fails with reason ``secagg``
and the model stays as it was; a forged masked vector is refused, counted, and reveals no
one."""

from __future__ import annotations

import os
import signal
import threading
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from conftest import read_metrics

pytest.importorskip("cryptography")
import zenoh
from secagg_apps import target

from kcfed.atomic import read_npz
from kcfed.launch import Federation
from kcfed.protocol.codec import decode
from kcfed.protocol.keys import Keys
from kcfed.protocol.link import build_config

pytestmark = pytest.mark.slow

APP = "secagg_apps:make_client"
N = {f"c{i}": 10 + i for i in range(8)}


def _start(fed: Federation, state: Path, rounds: int, extra: list[str], on: Any = None
           ) -> Spy:
    """The server, the spy (connected before any client), then the 8 clients."""
    fed.start_server(rounds=rounds, min_clients=8, state=state, round_timeout=60,
                     join_timeout=180, extra=["--secure-aggregation", *extra])
    spy = Spy(fed, on)
    for i, (cid, n) in enumerate(N.items()):
        fed.start_client(cid, app=APP, join_timeout=120,
                         extra=["--app-arg", f"seed={i}", "--app-arg", f"n={n}"])
    return spy


def _expected(ids: list[str], rounds: int) -> np.ndarray:
    """``w`` after ``rounds`` plain weighted FedAvg rounds of ``ids`` (from w = 0)."""
    w = np.array([N[c] for c in ids], np.float64)
    m = sum(w[k] * target(int(c[1:])).astype(np.float64) for k, c in enumerate(ids)) / w.sum()
    return m * (1 - 0.5**rounds)


class Spy:
    """A raw zenoh peer on ``kcfed/<fed>/reply/**``: every frame, decoded; ``on`` is called with
    each (client id, message) on zenoh's thread."""

    def __init__(self, fed: Federation, on: Any = None) -> None:
        self.keys = Keys(fed.federation)
        self.seen: list[tuple[str, Any]] = []
        self.lock = threading.Lock()
        self.on = on
        conf = build_config(mode="client", connect=[fed.endpoint], connect_timeout_s=120)
        self.session = zenoh.open(conf)
        self.sub = self.session.declare_subscriber(self.keys.reply("*"), self._grab)

    def _grab(self, sample: zenoh.Sample) -> None:
        try:
            msg = decode(sample.payload.to_bytes())
        except Exception:
            return
        cid = str(sample.key_expr).rsplit("/", 1)[-1]
        with self.lock:
            self.seen.append((cid, msg))
        if self.on is not None:
            self.on(cid, msg)

    def kinds(self, kind: str) -> list[tuple[str, Any]]:
        with self.lock:
            return [(c, m) for c, m in self.seen if m.kind == kind]

    def close(self) -> None:
        self.sub.undeclare()
        self.session.close()


def test_secure_mean_over_zenoh_equals_the_plain_mean_and_a_spy_learns_nothing(
        fed: Federation, tmp_path: Path) -> None:
    state = tmp_path / "state"
    spy = _start(fed, state, rounds=2, extra=["--secagg", "clip=1.0,bits=20"])
    try:
        fed.wait_server(timeout=240)
    finally:
        spy.close()
    assert set(fed.wait_clients(timeout=30).values()) == {0}
    rounds = [r for r in read_metrics(state) if r["event"] == "round"]
    assert [r["round"] for r in rounds] == [1, 2]
    bound = 0.0
    for r in rounds:
        (group,) = r["secagg"]
        assert group["status"] == "ok" and group["summed"] == 8, group
        bound += group["error_bound"]
    got = read_npz(state / "global_model.npz")["global/w"].astype(np.float64)
    err = np.abs(got - _expected(sorted(N), 2)).max()
    assert err <= bound + 1e-6, (err, bound)
    # what the spy saw: fit replies with metrics and keys but no arrays ...
    fits = spy.kinds("reply")
    assert len([1 for _, m in fits if m.op == "fit"]) == 16
    assert all(not r.arrays for _, m in fits if m.op == "fit" for r in m.results.values())
    # ... and masked vectors that do not follow the deltas (round 1's delta is target / 2)
    masked = spy.kinds("secagg_masked")
    assert len(masked) == 16
    for cid, m in masked:
        delta = target(int(cid[1:])).astype(np.float64)
        y = m.masked.astype(np.float64)
        assert abs(np.corrcoef(y, delta)[0, 1]) < 0.15, cid
    # (the same test on an unmasked quantised delta: the correlation is ~1)
    q = np.rint((delta / 2 + 1.0) * ((2**20 - 1) / 2.0))
    assert np.corrcoef(q, delta)[0, 1] > 0.99


def _kill_after(fed: Federation, kind: str, victims: list[str]) -> Any:
    """A spy callback that SIGKILLs each victim as soon as its ``kind`` message is seen."""
    killed: set[str] = set()

    def on(cid: str, msg: Any) -> None:
        if msg.kind == kind and cid in victims and cid not in killed:
            killed.add(cid)
            os.kill(fed.procs[cid].pid, signal.SIGKILL)
    return on


def test_two_clients_sigkilled_after_stage_one_are_recovered_through_the_shares(
        fed: Federation, tmp_path: Path) -> None:
    state = tmp_path / "state"
    victims = ["c6", "c7"]
    # stage 2 one client at a time (a tiny byte budget), in id order: the victims come last
    spy = _start(fed, state, rounds=1, extra=["--secagg", "timeout=20", "--max-inflight-mb",
                                              "0.001"], on=_kill_after(fed, "secagg_shares",
                                                                       victims))
    try:
        fed.wait_server(timeout=240)
    finally:
        spy.close()
    codes = fed.wait_clients(timeout=30)
    log = fed.server.output()[-4000:] if fed.server is not None else ""
    assert {c: codes[c] for c in victims} == {"c6": -signal.SIGKILL, "c7": -signal.SIGKILL}, codes
    (r,) = [r for r in read_metrics(state) if r["event"] == "round"]
    (group,) = r["secagg"]
    assert group["status"] == "ok" and group["summed"] == 6, (group, r["failures"], log)
    assert r["failures"] == {"secagg_dropout": 2}, (r["failures"], log)
    survivors = sorted(set(N) - set(victims))
    got = read_npz(state / "global_model.npz")["global/w"].astype(np.float64)
    assert np.abs(got - _expected(survivors, 1)).max() <= group["error_bound"] + 1e-6
    assert not [c for c, _ in spy.kinds("secagg_masked") if c in victims]


def test_too_many_gone_fails_the_round_with_reason_secagg_and_reveals_nothing(
        fed: Federation, tmp_path: Path) -> None:
    state = tmp_path / "state"
    victims = ["c4", "c5", "c6", "c7"]  # 4 of 8 left: fewer than the threshold 5
    spy = _start(fed, state, rounds=1, extra=["--secagg", "threshold=5,timeout=20",
                                              "--max-inflight-mb", "0.001"],
                 on=_kill_after(fed, "secagg_shares", victims))
    try:
        rc = fed.server.wait(240) if fed.server is not None else None
    finally:
        spy.close()
    fed.wait_clients(timeout=30)
    (r,) = [r for r in read_metrics(state) if r["event"] == "round"]
    (group,) = r["secagg"]
    assert group["status"] == "failed" and "no sum revealed" in group["reason"], group
    assert r["failures"] == {"secagg": 8}
    # the round is recorded and the run ends with its one-line reason: no fit succeeded
    assert rc == 1 and "secagg x8" in fed.server.output()
    np.testing.assert_array_equal(read_npz(state / "global_model.npz")["global/w"], 0.0)
    assert not spy.kinds("secagg_reveal")  # nobody was asked to unmask


def test_a_forged_masked_vector_is_refused_counted_and_reveals_no_one(
        fed: Federation, tmp_path: Path) -> None:
    """A peer puts a malformed masked vector for c7 on c7's reply key (a malicious c7, as the
    federation has no access control here) while stage 2 runs one client at a time in id
    order: the server refuses it (``secagg_size``), leaves c7 out, rebuilds only c7's mask key
    and sums the other seven."""
    state = tmp_path / "state"
    first = threading.Event()
    session: list[str] = []

    def on(cid: str, msg: Any) -> None:
        if msg.kind == "secagg_masked" and not first.is_set():
            session.append(msg.session)
            first.set()

    spy = _start(fed, state, rounds=1, extra=["--secagg", "timeout=20", "--max-inflight-mb",
                                              "0.001"], on=on)
    try:
        assert first.wait(180), "no masked vector seen"
        from kcfed.protocol.codec import encode
        from kcfed.protocol.messages import SecAggMasked

        forged = SecAggMasked(client_id="c7", session=session[0],
                              masked=np.zeros(10, "<u4"))
        spy.session.put(spy.keys.reply("c7"), bytes(encode(forged)),
                        congestion_control=zenoh.CongestionControl.BLOCK)
        fed.wait_server(timeout=240)
    finally:
        spy.close()
    assert set(fed.wait_clients(timeout=30).values()) == {0}
    (r,) = [r for r in read_metrics(state) if r["event"] == "round"]
    (group,) = r["secagg"]
    assert group["status"] == "ok" and group["summed"] == 7, group
    assert group["refused"] == {"c7": "size"}
    assert r["rejections_total"].get("secagg_size", 0) >= 1
    assert r["failures"] == {"secagg_dropout": 1}
    got = read_npz(state / "global_model.npz")["global/w"].astype(np.float64)
    others = sorted(set(N) - {"c7"})
    assert np.abs(got - _expected(others, 1)).max() <= group["error_bound"] + 1e-6
    reveals = spy.kinds("secagg_reveal")
    assert len(reveals) == 7
    for _, m in reveals:  # c7's mask key only; never its self mask, nobody else's mask key
        assert set(m.mask_key_shares) <= {"c7"} and "c7" not in m.self_mask_shares
