"""Faults across real links: every node in its own network namespace (``kcfed.launch.netns``).

The server, the hub router, two site routers and two factories per site each run in their own
network stack, joined by veth links (site uplinks shaped to 10 Mbit/s with ``tbf``). Links are cut
with ``ip link set ... down``, routers SIGKILLed and restarted. Each test checks what the loopback
fault tests check (``tests/test_faults.py``): nothing lost, nothing accepted twice, and the final
model equal to the average of the replies each round's record lists. Root only; skipped with the
reason otherwise. ``pytest -s`` prints what each test measured.
"""

from __future__ import annotations

import os
import signal
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from conftest import TESTS, read_metrics
from test_faults import log_time, replay, rounds_of, toy, wait_for

from kcfed.atomic import read_npz
from kcfed.launch import Proc, netns
from kcfed.launch.netns import Net, Topology

pytestmark = pytest.mark.slow

TOY = "apps:make_client"
TARGETS = {"s0f0": 2.0, "s0f1": 4.0, "s1f0": 6.0, "s1f1": 8.0}


@pytest.fixture
def net(request: pytest.FixtureRequest, tmp_path: Path) -> Iterator[Net]:
    """Two sites of two factories; ``indirect`` parametrisation gives the routers' lease."""
    reason = netns.unavailable()
    if reason is not None:
        pytest.skip(reason)
    path = os.pathsep.join([str(TESTS), os.environ.get("PYTHONPATH", "")]).rstrip(os.pathsep)
    topo = Topology(sites=(2, 2), uplink_mbit=10, router_lease_ms=getattr(request, "param", None))
    n = Net(tmp_path, topo, env={"PYTHONPATH": path})
    try:
        yield n.build()
    finally:
        n.close()
        for p in n.procs.values():
            assert not p.alive(), f"{p.name} (pid {p.pid}) still running"
        assert not [x for x in netns.namespaces() if x.startswith(n.prefix)]


def start(net: Net, state: Path, *, rounds: int, delay: float = 1.0, lease_ms: dict | None = None,
          server_extra: tuple[str, ...] = ()) -> None:
    """Routers, the server (all four factories needed) and the toy factories."""
    net.start_routers()
    net.start_server(rounds=rounds, min_clients=4, state=state, round_timeout=60,
                     join_timeout=90, extra=server_extra)
    for f, target in TARGETS.items():
        lease = (lease_ms or {}).get(f)
        extra = [*toy(target, delay), *(["--lease-ms", str(lease)] if lease else [])]
        net.start_factory(f, app=TOY, join_timeout=90, extra=extra)


def check_books(net: Net, state: Path, rounds: int) -> dict[int, dict]:
    """Every round recorded once, nothing accepted twice, the model the records imply."""
    done = rounds_of(state)
    assert sorted(done) == list(range(1, rounds + 1))
    end = read_metrics(state)[-1]
    assert end["event"] == "end"
    assert "duplicate" not in end["rejections"], end["rejections"]
    # a round without any reply leaves the model as it was
    np.testing.assert_allclose(read_npz(state / "global_model.npz")["global/w"],
                               replay({k: r for k, r in done.items() if r["fit_clients"]},
                                      TARGETS), rtol=1e-6)
    codes = {f: net.procs[f].wait(30) for f in TARGETS}
    assert codes == dict.fromkeys(TARGETS, 0), {f: net.procs[f].output()[-800:] for f in codes}
    return done


def cut_for(net: Net, node: str, seconds: float) -> tuple[float, float]:
    """Cut ``node``'s uplink for ``seconds``; the wall-clock times of the cut and the restore."""
    t_cut = time.time()
    net.cut(node)
    time.sleep(seconds)
    net.restore(node)
    return t_cut, time.time()


def clients_and_failures(done: dict[int, dict]) -> dict[int, tuple[list[str], dict]]:
    return {k: (sorted(r["fit_clients"]), r["failures"]) for k, r in done.items()}


def the_server(net: Net) -> Proc:
    assert net.server is not None
    return net.server


def fitting(net: Net, nodes: list[str], rnd: int) -> bool:
    return all(f"round {rnd}: fit" in net.procs[n].output() for n in nodes)


@pytest.mark.parametrize("net", [None, 2000], indirect=True, ids=["lease-10s", "lease-2s"])
def test_a_site_uplink_cut_for_5_s_mid_round(net: Net, tmp_path: Path) -> None:
    """The rule of docs/reliability.md: a cut shorter than the routers' lease (zenoh's default
    10 s) is only a delay, the site's replies arrive after the restore and its clients finish
    the round late; a longer one drops the site's session at the hub, so its clients are
    ``disconnected`` failures of that round and rejoin for the next."""
    state = tmp_path / "state"
    start(net, state, rounds=4)
    wait_for(lambda: fitting(net, ["s1f0", "s1f1"], 2), 120, "round 2 on site s1")
    t_cut, t_back = cut_for(net, "s1", 5)
    net.wait_server(timeout=120)
    done = check_books(net, state, 4)
    seen = clients_and_failures(done)
    everyone: tuple[list[str], dict] = (sorted(TARGETS), {})
    late = read_metrics(state)[-1]["rejections"]
    if net.topology.router_lease_ms is None:
        assert all(v == everyone for v in seen.values()), seen
        assert done[2]["time"] > t_back  # round 2 waited for site s1, it did not drop it
        assert late == {}, late
    else:
        assert seen[2] == (["s0f0", "s0f1"], {"disconnected": 2}), seen
        assert done[2]["time"] < t_back  # closed while s1 was cut off
        assert seen[3] == seen[4] == everyone, seen
        assert set(late) <= {"stale"}, late  # a reply of the old round is never averaged
    print(f"\nsite s1 uplink cut 5 s in round 2, router lease"
          f" {net.topology.router_lease_ms or 10000} ms: round 2 closed"
          f" {done[2]['time'] - t_cut:.2f} s after the cut ({done[2]['duration_s']:.1f} s long),"
          f" clients and failures per round {seen}, late replies {late}")


def test_a_site_router_sigkilled_and_restarted(net: Net, tmp_path: Path) -> None:
    """Its factories are failures for the round they were in, reconnect to the restarted
    router by themselves, and take part in the rounds after."""
    state = tmp_path / "state"
    start(net, state, rounds=5)
    wait_for(lambda: fitting(net, ["s1f0", "s1f1"], 2), 120, "round 2 on site s1")
    router = net.procs["s1"]
    t_kill = time.time()
    router.signal(signal.SIGKILL)
    router.wait(10)
    router.stop()
    wait_for(lambda: 2 in rounds_of(state), 60, "round 2 to close")
    t_restart = time.time()
    net.start_router("s1")
    net.wait_server(timeout=120)
    done = check_books(net, state, 5)
    assert done[2]["failures"] == {"disconnected": 2}, done[2]
    assert sorted(done[2]["fit_clients"]) == ["s0f0", "s0f1"]
    back = [r for r in done if r > 2 and sorted(done[r]["fit_clients"]) == sorted(TARGETS)]
    assert back and back[-1] == 5, {k: sorted(r["fit_clients"]) for k, r in done.items()}
    server = the_server(net)
    rejoin = [t for f in ("s1f0", "s1f1")
              if (t := log_time(server, rf"client {f} connected", after=t_restart)) is not None]
    assert len(rejoin) == 2, server.output()[-2000:]
    print(f"\nsite router s1 SIGKILLed in round 2: round 2 closed"
          f" {done[2]['time'] - t_kill:.2f} s after the kill without s1's 2 clients; they were"
          f" back {max(rejoin) - t_restart:.2f} s after the router's restart, in rounds {back}")


def test_a_factory_cut_off_longer_than_its_lease(net: Net, tmp_path: Path) -> None:
    """s0f1 announces a 1 s lease; its link is down 6 s in round 2: it is excluded from that
    round, reconnects by itself when the link is back, and takes part later."""
    state = tmp_path / "state"
    start(net, state, rounds=6, lease_ms={"s0f1": 1000})
    wait_for(lambda: fitting(net, ["s0f1"], 2), 120, "round 2 on s0f1")
    t_cut = time.time()
    net.cut("s0f1")
    wait_for(lambda: 2 in rounds_of(state), 60, "round 2 to close")
    time.sleep(max(0.0, t_cut + 6 - time.time()))
    net.restore("s0f1")
    t_back = time.time()
    net.wait_server(timeout=150)
    done = check_books(net, state, 6)
    assert done[2]["failures"] == {"disconnected": 1}, done[2]
    assert "s0f1" not in done[2]["fit_clients"] and len(done[2]["fit_clients"]) == 3
    later = [r for r in done if r > 2 and "s0f1" in done[r]["fit_clients"]]
    assert later and later[-1] == 6, {k: sorted(r["fit_clients"]) for k, r in done.items()}
    server = the_server(net)
    gone = log_time(server, r"client s0f1 left", after=t_cut - 1)
    again = log_time(server, r"client s0f1 connected", after=t_back)
    assert gone is not None and again is not None, server.output()[-2000:]
    late = read_metrics(state)[-1]["rejections"]
    print(f"\nfactory s0f1 (lease 1 s) cut 6 s in round 2: excluded {gone - t_cut:.2f} s after"
          f" the cut, back {again - t_back:.2f} s after the restore, in rounds {later};"
          f" late replies counted as {late}")


def test_the_server_link_cut(net: Net, tmp_path: Path) -> None:
    """The server's link is down 6 s, longer than the 2 s lease it announces: the hub drops its
    session, so the clients see the server leave and wait for it. The server, holding the hub's
    10 s lease, sees its clients go only when the link is back and the hub refuses the old
    connection; it closes that round without replies, reconnects at once, and the run goes on
    with everyone."""
    state = tmp_path / "state"
    start(net, state, rounds=5, server_extra=("--lease-ms", "2000"))
    wait_for(lambda: fitting(net, list(TARGETS), 2), 120, "round 2 on every factory")
    t_cut, t_back = cut_for(net, "server", 6)
    net.wait_server(timeout=150)
    done = check_books(net, state, 5)
    seen = clients_and_failures(done)
    assert seen[2] == ([], {"disconnected": 4}), seen  # the server saw everyone go
    assert seen[3] == seen[4] == seen[5] == (sorted(TARGETS), {}), seen
    waited = [t for f in TARGETS
              if (t := log_time(net.procs[f], "server went away", after=t_cut - 1)) is not None]
    assert len(waited) == len(TARGETS), {f: net.procs[f].output()[-500:] for f in TARGETS}
    print(f"\nserver link cut 6 s in round 2 (server lease 2 s): the clients saw it go"
          f" {max(waited) - t_cut:.2f} s after the cut and waited; the server closed"
          f" round 2 {done[2]['time'] - t_back:.2f} s after the restore without replies, then"
          f" rounds 3-5 with all four")
