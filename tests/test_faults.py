"""Faults in live federations: crashed, frozen, missing clients and replayed messages.

Each test runs the real CLIs as OS processes over zenoh on 127.0.0.1 (free ports, multicast off,
bounded waits, processes stopped by PID through the launcher) and prints what it measured
(``pytest -s`` shows it).
"""

from __future__ import annotations

import json
import re
import signal
import threading
import time
from datetime import datetime
from pathlib import Path

import numpy as np
import pytest
import zenoh
from conftest import read_metrics

from kcfed.atomic import read_npz
from kcfed.launch import Federation, Proc
from kcfed.protocol.codec import decode
from kcfed.protocol.keys import Keys
from kcfed.protocol.link import build_config

pytestmark = pytest.mark.slow

TOY = "apps:make_client"


def wait_for(pred, timeout: float, what: str) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if pred():
            return
        time.sleep(0.05)
    raise AssertionError(f"timed out after {timeout} s waiting for {what}")


def log_time(proc: Proc, pattern: str, after: float = 0.0) -> float | None:
    """The wall-clock time of the first log line of ``proc`` matching ``pattern`` from ``after``."""
    for line in proc.output().splitlines():
        m = re.match(r"(\d{4}-\d\d-\d\d \d\d:\d\d:\d\d,\d{3}) ", line)
        if m and re.search(pattern, line):
            t = datetime.strptime(m.group(1), "%Y-%m-%d %H:%M:%S,%f").timestamp()
            if t >= after:
                return t
    return None


def rounds_of(state: Path) -> dict[int, dict]:
    if not (state / "metrics.jsonl").exists():
        return {}
    return {r["round"]: r for r in read_metrics(state) if r["event"] == "round"}


def replay(rounds: dict[int, dict], targets: dict[str, float]) -> np.float32:
    """The toy model after these rounds if exactly each round's ``fit_clients`` were averaged."""
    w = np.float32(0.0)
    for r in sorted(rounds):
        deltas = [np.float32(w + np.float32(0.5) * (np.float32(targets[c]) - w)) - w
                  for c in rounds[r]["fit_clients"]]
        w = np.float32(np.float64(w) + np.mean(np.array(deltas, np.float64)))
    return w


def toy(target: float, delay: float) -> list[str]:
    return ["--app-arg", f"target={target}", "--app-arg", f"delay={delay}"]


def test_a_quarter_of_the_clients_sigkilled_mid_round(fed: Federation, tmp_path: Path) -> None:
    state = tmp_path / "state"
    fed.start_server(rounds=4, min_clients=8, state=state, round_timeout=60, join_timeout=90)
    names = [f"c{i}" for i in range(8)]
    for n in names:
        fed.start_client(n, app=TOY, join_timeout=90, extra=toy(2, 1.5))
    victims = [fed.procs["c6"], fed.procs["c7"]]
    wait_for(lambda: all("round 2: fit" in v.output() for v in victims), 120, "round 2 on c6, c7")
    t_kill = time.time()
    for v in victims:
        v.signal(signal.SIGKILL)
    for v in victims:
        v.wait(10)
        v.stop()
    wait_for(lambda: 2 in rounds_of(state), 60, "round 2 to close")
    t_close = rounds_of(state)[2]["time"]
    t_restart = time.time()
    for n in ("c6", "c7"):  # same ids: they rejoin
        fed.start_client(n, app=TOY, join_timeout=90, extra=toy(2, 1.5))
    fed.wait_server(timeout=120)

    rounds = rounds_of(state)
    assert sorted(rounds) == [1, 2, 3, 4]
    assert rounds[2]["failures"] == {"disconnected": 2}
    assert rounds[2]["fit"]["num_results"] == 6 and rounds[2]["num_clients"] == 8
    assert sorted(rounds[2]["fit_clients"]) == names[:6]
    for r in (3, 4):  # the restarted clients take part in the next rounds
        assert sorted(rounds[r]["fit_clients"]) == names, r
        assert rounds[r]["failures"] == {}
    seen = [log_time(fed.server, rf"client {n} left", after=t_kill - 1) for n in ("c6", "c7")]
    assert all(t is not None for t in seen), fed.server.output()[-2000:]
    detect = max(seen) - t_kill
    rejoin = [log_time(fed.server, rf"client {n} connected", after=t_restart) for n in ("c6", "c7")]
    assert all(t is not None for t in rejoin)
    print(f"\nSIGKILL of 2 of 8 clients: gone after {detect * 1000:.0f} ms (log resolution 1 ms),"
          f" round closed {t_close - t_kill:.2f} s after the kill (the survivors' 1.5 s fit),"
          f" restarted clients rejoined {max(rejoin) - t_restart:.2f} s after their start")
    assert detect < 2.0
    assert t_close - t_kill < 10  # far below the 60 s deadline
    np.testing.assert_allclose(read_npz(state / "global_model.npz")["global/w"],
                               replay(rounds, dict.fromkeys(names, 2.0)), rtol=1e-6)


def test_min_clients_not_met_is_a_bounded_one_line_error(fed: Federation, tmp_path: Path) -> None:
    state = tmp_path / "state"
    fed.start_server(rounds=10, min_clients=3, state=state, round_timeout=30, join_timeout=3)
    for n in ("a", "b", "c"):
        fed.start_client(n, app=TOY, extra=toy(2, 0.3))
    wait_for(lambda: 1 in rounds_of(state), 60, "round 1")
    t_kill = time.monotonic()
    fed.procs["c"].signal(signal.SIGKILL)
    rc = fed.server.wait(30)
    waited = time.monotonic() - t_kill
    lines = fed.server.output().strip().splitlines()
    assert rc == 1, lines[-5:]
    assert re.fullmatch(r"error: only 2 of the 3 clients needed \(min_clients\) were connected"
                        r" within 3 s: a, b", lines[-1]), lines[-1]
    end = read_metrics(state)[-1]
    assert end["event"] == "end"
    print(f"\nmin_clients=3 with 2 left: server exited {waited:.2f} s after the kill"
          f" (join timeout 3 s): {lines[-1]}")
    assert waited < 3 + 5


def test_frozen_client_is_excluded_and_its_late_reply_dropped(fed: Federation,
                                                              tmp_path: Path) -> None:
    state = tmp_path / "state"
    fed.start_server(rounds=12, min_clients=3, state=state, round_timeout=30, join_timeout=60)
    targets = {"h0": 2.0, "h1": 2.0, "h2": 2.0, "frozen": 50.0}
    # the victim is slow in round 2 only, so its answer is still to come after it wakes up;
    # it connects first, so that round 1 (which needs 3 clients) includes it
    victim = fed.start_client(
        "frozen", app="fault_apps:make_slow_in_one_round",
        extra=["--lease-ms", "1000", "--app-arg", "slow_round=2", "--app-arg", "slow_delay=7",
               "--app-arg", "target=50", "--app-arg", "delay=1.0"])
    wait_for(lambda: "client frozen connected" in fed.server.output(), 60, "the victim to join")
    for n in ("h0", "h1", "h2"):
        fed.start_client(n, app=TOY, extra=toy(targets[n], 1.0))
    wait_for(lambda: 1 in rounds_of(state), 60, "round 1")
    assert "frozen" in rounds_of(state)[1]["fit_clients"]  # it took part before freezing
    wait_for(lambda: "round 2: fit" in victim.output(), 30, "round 2 on the victim")
    t_stop = time.time()
    victim.signal(signal.SIGSTOP)
    wait_for(lambda: 2 in rounds_of(state), 30, "round 2 to close")
    t_close = rounds_of(state)[2]["time"]
    time.sleep(max(0.0, t_stop + 3.0 - time.time()))
    victim.signal(signal.SIGCONT)
    fed.wait_server(timeout=120)

    rounds = rounds_of(state)
    assert sorted(rounds) == list(range(1, 13))
    assert rounds[2]["failures"] == {"disconnected": 1}
    assert "frozen" not in rounds[2]["fit_clients"]
    gone = log_time(fed.server, r"client frozen left", after=t_stop - 1)
    assert gone is not None
    end = read_metrics(state)[-1]
    late = {k: v for k, v in end["rejections"].items()
            if k in ("stale", "duplicate", "unknown_task")}
    print(f"\nSIGSTOP with --lease-ms 1000 on the client (server lease default): excluded after"
          f" {gone - t_stop:.2f} s, round closed {t_close - t_stop:.2f} s after the freeze"
          f" (deadline 30 s); late reply counted as {late}; rounds with the victim after it woke:"
          f" {[r for r in rounds if r > 2 and 'frozen' in rounds[r]['fit_clients']]}")
    assert gone - t_stop < 3.0
    assert late == {"stale": 1}, end["rejections"]
    # the final model is what the clients each round's record names give: the stale reply was
    # never averaged in (its delta, from round 2's model, would not fit any later round)
    np.testing.assert_allclose(read_npz(state / "global_model.npz")["global/w"],
                               replay(rounds, targets), rtol=1e-6)


def test_replayed_replies_and_tasks_are_dropped(fed: Federation, tmp_path: Path) -> None:
    state = tmp_path / "state"
    fed.start_server(rounds=3, min_clients=2, state=state, round_timeout=30, join_timeout=60)
    keys = Keys(fed.federation)
    captured: list[tuple[str, bytes]] = []
    lock = threading.Lock()

    def grab(sample: zenoh.Sample) -> None:
        with lock:
            captured.append((str(sample.key_expr), sample.payload.to_bytes()))

    conf = build_config(mode="client", connect=[fed.endpoint], connect_timeout_s=10)
    with zenoh.open(conf) as session:
        subs = [session.declare_subscriber(keys.reply("a"), grab),
                session.declare_subscriber(keys.task("a"), grab)]
        for n, target in (("a", 2), ("b", 4)):
            fed.start_client(n, app=TOY, extra=toy(target, 0.5))
        wait_for(lambda: any("/reply/" in k for k, _ in captured), 60, "a reply of a")
        with lock:
            reply = next(p for k, p in captured if "/reply/" in k)
            task = next(p for k, p in captured if "/task/" in k and decode(p).kind == "task")
        pub = dict(congestion_control=zenoh.CongestionControl.BLOCK)
        session.put(keys.reply("a"), reply, **pub)  # the same reply again: duplicate
        session.put(keys.reply("a"), reply, **pub)
        session.put(keys.reply("b"), reply, **pub)  # a's reply on b's key: client_mismatch
        session.put(keys.task("a"), task, **pub)  # the same task again: the client drops it
        fed.wait_server(timeout=60)
        for s in subs:
            s.undeclare()
    assert fed.wait_clients(timeout=30) == {"a": 0, "b": 0}
    end = read_metrics(state)[-1]
    assert end["rejections"] == {"duplicate": 2, "client_mismatch": 1}, end
    assert end["failures"] == {}
    m = re.search(r"client a rejected (\d+) messages by reason: (\{.*\})", fed.procs["a"].output())
    assert m and json.loads(m.group(2)) == {"duplicate": 1}, fed.procs["a"].output()[-1500:]
    # the replays changed nothing: w moves halfway to the mean target 3 each round
    w = 0.0
    for _ in range(3):
        w += 0.5 * (3.0 - w)
    np.testing.assert_allclose(read_npz(state / "global_model.npz")["global/w"], w, rtol=1e-6)


def test_time_to_resume_after_a_server_sigkill(fed: Federation, tmp_path: Path) -> None:
    state = tmp_path / "state"
    args = dict(rounds=5, min_clients=2, state=state, round_timeout=30, join_timeout=60)
    fed.start_server(**args)
    for n, target in (("a", 2), ("b", 4)):
        fed.start_client(n, app=TOY, extra=toy(target, 0.3))
    wait_for(lambda: len(rounds_of(state)) >= 2, 60, "two completed rounds")
    fed.server.signal(signal.SIGKILL)
    fed.server.wait(10)
    done = len(rounds_of(state))
    t_start = time.time()
    fed.start_server(name="server2", **args)
    wait_for(lambda: len(rounds_of(state)) > done, 60, "a round after the restart")
    first = rounds_of(state)[done + 1]
    back = [log_time(fed.server, rf"client {n} connected", after=t_start) for n in ("a", "b")]
    fed.wait_server(timeout=60)
    assert sorted(rounds_of(state)) == [1, 2, 3, 4, 5]
    assert all(t is not None for t in back)
    resumed = first["time"] - first["duration_s"] - t_start
    print(f"\nserver SIGKILL after round {done}: restarted server had both clients back"
          f" {max(back) - t_start:.2f} s after its start (process start included) and began"
          f" round {done + 1} after {resumed:.2f} s")
    assert resumed < 20
