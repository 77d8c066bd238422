"""The network-namespace harness (``kcfed.launch.netns``): its plan without a network, then (as
root only) what it builds, shapes, cuts and removes."""

from __future__ import annotations

import os
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from kcfed.launch import LaunchError, netns
from kcfed.launch.netns import Net, Topology


def test_the_plan_of_a_topology() -> None:
    topo = Topology(sites=(2, 1), uplink_mbit=10)
    links = topo.links()
    assert [(k.node, k.up) for k in links] == [
        ("server", "hub"), ("s0", "hub"), ("s0f0", "s0"), ("s0f1", "s0"), ("s1", "hub"),
        ("s1f0", "s1")]
    assert [k.index for k in links] == list(range(1, 7))  # one /24 per link, none shared
    assert topo.factories == ["s0f0", "s0f1", "s1f0"] and topo.site_names == ["s0", "s1"]
    assert {k.node: k.mbit for k in links} == {"server": None, "s0": 10, "s0f0": None,
                                               "s0f1": None, "s1": 10, "s1f0": None}
    s0 = links[1]
    assert (s0.upper_addr, s0.lower_addr) == ("10.231.2.1", "10.231.2.2")
    assert s0.ends() == (("hub", "s0"), ("s0", "uplink"))


def test_where_each_node_listens_and_connects(tmp_path: Path) -> None:
    net = Net(tmp_path, Topology(sites=(1, 1)))  # nothing is built until needed
    assert net.listen("hub") == ["tcp/10.231.1.1:7447", "tcp/10.231.2.1:7447",
                                 "tcp/10.231.4.1:7447"]
    assert net.listen("s0") == ["tcp/10.231.3.1:7447"]
    assert net.endpoint("server") == "tcp/10.231.1.1:7447"
    assert net.endpoint("s1") == "tcp/10.231.4.1:7447"
    assert net.endpoint("s1f0") == "tcp/10.231.5.1:7447"
    assert net.ns("s1f0") == net.prefix + "s1f0" and net.prefix.startswith(netns.PREFIX)
    with pytest.raises(KeyError):
        net.ns("s2")
    net.close()


@pytest.mark.parametrize("bad", [dict(sites=()), dict(sites=(-1,)), dict(uplink_mbit=0),
                                 dict(shaper="netem"), dict(sites=(100,) * 3)])
def test_bad_topologies_are_refused(bad: dict) -> None:
    with pytest.raises(ValueError):
        Topology(**bad)


# --------------------------------------------------------------- as root, in namespaces

def ours(net: Net) -> list[str]:
    return [n for n in netns.namespaces() if n.startswith(net.prefix)]


@pytest.fixture
def root() -> None:
    reason = netns.unavailable()
    if reason is not None:
        pytest.skip(reason)


@pytest.fixture
def net(root: None, tmp_path: Path) -> Iterator[Net]:
    n = Net(tmp_path, Topology(sites=(1,), uplink_mbit=20, factory_mbit=5, shaper="htb"))
    try:
        yield n.build()
    finally:
        n.close()
        assert ours(n) == []
        for p in n.procs.values():
            assert not p.alive(), f"{p.name} (pid {p.pid}) still running"


def run_in(net: Net, node: str, code: str, timeout: float = 20) -> str:
    proc = net.spawn(f"py-{node}-{len(net.procs)}", node, ["-c", code])
    rc = proc.wait(timeout)
    assert rc == 0, proc.output()
    return proc.output()


CONNECT = """
import socket, sys
s = socket.socket(); s.settimeout(1.0)
try:
    s.connect((sys.argv[1] if len(sys.argv) > 1 else "{addr}", {port})); print("connected")
except OSError as exc:
    print("refused" if isinstance(exc, ConnectionRefusedError) else "unreachable", exc)
"""


def test_build_makes_namespaces_addresses_and_shaping_and_close_removes_them(net: Net) -> None:
    assert sorted(ours(net)) == sorted(net.prefix + n for n in ("hub", "server", "s0", "s0f0"))
    assert "qdisc htb" in net.qdisc("s0") and "qdisc htb" in net.qdisc("s0f0")
    classes = subprocess.run(["tc", "-n", net.ns("hub"), "class", "show", "dev", "s0"],
                             capture_output=True, text=True, check=True).stdout
    assert "rate 20Mbit" in classes, classes
    assert "htb" not in net.qdisc("server")  # unshaped
    # the addresses exist only in the namespaces, and lo is up in each
    assert "10.231." not in subprocess.run(["ip", "-o", "addr"], capture_output=True,
                                           text=True).stdout
    out = run_in(net, "s0f0", "import subprocess; print(subprocess.run(['ip', '-o', 'addr'],"
                 " capture_output=True, text=True).stdout)")
    assert "10.231.3.2/24" in out and "127.0.0.1/8" in out


def test_tbf_shaping(root: None, tmp_path: Path) -> None:
    with Net(tmp_path, Topology(sites=(0,), uplink_mbit=100)) as n:
        assert n.qdisc("s0").count("qdisc tbf") == 2 and "rate 100Mbit" in n.qdisc("s0")
    assert ours(n) == []


def test_the_pid_of_a_process_is_its_python_pid_and_stop_ends_it(net: Net) -> None:
    proc = net.spawn("sleeper", "s0", ["-c", "import os, time; print(os.getpid(), flush=True);"
                                       " time.sleep(60)"])
    deadline = time.monotonic() + 20
    while not proc.output().strip():
        assert proc.alive() and time.monotonic() < deadline, proc.output()
        time.sleep(0.05)
    assert proc.output().split() == [str(proc.pid)]
    assert proc.stop(grace=5) == -15 and not proc.alive()


def test_cut_and_restore_a_link(net: Net) -> None:
    code = CONNECT.format(addr=net.links["s0f0"].upper_addr, port=9)
    assert run_in(net, "s0f0", code).startswith("refused")  # reachable, nothing listening
    net.cut("s0f0")
    assert run_in(net, "s0f0", code).startswith("unreachable")
    net.restore("s0f0")
    assert run_in(net, "s0f0", code).startswith("refused")


def test_a_failed_build_leaves_nothing(root: None, tmp_path: Path,
                                       monkeypatch: pytest.MonkeyPatch) -> None:
    def broken(*args: object) -> None:
        raise LaunchError("tc refused")

    monkeypatch.setattr(netns, "_shape", broken)
    n = Net(tmp_path, Topology(sites=(2,), factory_mbit=1))
    with pytest.raises(LaunchError, match="tc refused"):
        n.build()
    assert ours(n) == []
    n.close()


def test_leftovers_of_dead_runs_are_removed_and_live_ones_kept(root: None) -> None:
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"],
                          capture_output=True, text=True, check=True).stdout.strip()
    stale = f"{netns.PREFIX}{dead}x0bad-hub"
    live = f"{netns.PREFIX}{os.getpid()}x0ok-hub"
    for name in (stale, live):
        subprocess.run(["ip", "netns", "add", name], check=True)
    try:
        assert stale in netns.cleanup()
        left = netns.namespaces()
        assert stale not in left and live in left
    finally:
        netns.cleanup(live)
        netns.cleanup(stale)
    assert live not in netns.namespaces()


def test_a_net_never_closed_is_torn_down_at_exit(root: None, tmp_path: Path) -> None:
    code = ("import sys; from kcfed.launch.netns import Net, Topology\n"
            "n = Net(sys.argv[1], Topology(sites=(1,))).build()\n"
            "p = n.spawn('sleeper', 's0', ['-c', 'import time; time.sleep(60)'])\n"
            "print(n.prefix, p.pid, flush=True)\n")  # exits without close()
    out = subprocess.run([sys.executable, "-c", code, str(tmp_path)], capture_output=True,
                         text=True, timeout=60, env={**os.environ, "PYTHONPATH": os.pathsep.join(
                             sys.path)})
    assert out.returncode == 0, out.stderr
    prefix, pid = out.stdout.split()
    assert not [n for n in netns.namespaces() if n.startswith(prefix)]
    with pytest.raises(ProcessLookupError):
        os.kill(int(pid), 0)
