"""Federations across real links: every node in its own Linux network namespace.

A :class:`Topology` says what to build: the server, a hub router, site routers, factories per
site, and the rate of each kind of link. :class:`Net` builds it (one namespace per node, one veth
pair per link, addresses from ``10.231.0.0/16`` inside those namespaces only, rates shaped with
``tc`` ``tbf`` or ``htb``), starts the real CLIs inside the namespaces (``ip netns exec NS
python -m ...``; ``ip netns exec`` execs, so each :class:`~kcfed.launch.launcher.Proc`'s PID is
the Python process's), cuts and restores links (``ip link set DEV down/up`` on both ends), and
tears everything down by name: processes by PID, then every namespace whose name has its unique
prefix, also when building failed halfway, and at interpreter exit if :meth:`Net.close` was never
called. Nothing is created in the caller's own network namespace. Root (``CAP_NET_ADMIN``) is
needed; :func:`unavailable` says why not, for a test to skip with.

The tree, each ``--`` a veth link named after its lower node::

    server -- hub -- s0 -- s0f0, s0f1
                  \\- s1 -- s1f0, s1f1

Python::

    with Net(workdir, Topology(sites=(2, 2), uplink_mbit=10)) as net:
        net.start_routers()
        net.start_server(rounds=3, min_clients=4)
        for f in net.factories:
            net.start_factory(f, app="apps:make_client")
        net.cut("s1"); ...; net.restore("s1")
        net.wait_server(timeout=120)
"""

from __future__ import annotations

import atexit
import contextlib
import json
import logging
import os
import re
import shutil
import subprocess
import sys
import time
import uuid
import weakref
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

from kcfed.launch.launcher import Federation, LaunchError, Proc, client_argv, server_argv

log = logging.getLogger(__name__)

__all__ = ["PORT", "PREFIX", "Link", "Net", "Topology", "cleanup", "unavailable"]

PREFIX = "kcfn"
"""Every namespace a :class:`Net` makes is named ``kcfn<pid>x<hex>-<node>``."""

PORT = 7447
"""The port every router listens on (each namespace has its own stack, so one port is enough)."""

_NAME = re.compile(rf"^{PREFIX}(\d+)x[0-9a-f]+-")


def _ip(*args: str, check: bool = True, timeout: float = 15) -> subprocess.CompletedProcess[str]:
    res = subprocess.run(["ip", *args], capture_output=True, text=True, timeout=timeout)
    if check and res.returncode != 0:
        raise LaunchError(f"ip {' '.join(args)}: {res.stderr.strip() or res.returncode}")
    return res


def _tc(ns: str, *args: str) -> str:
    res = subprocess.run(["tc", "-n", ns, *args], capture_output=True, text=True, timeout=15)
    if res.returncode != 0:
        raise LaunchError(f"tc -n {ns} {' '.join(args)}: {res.stderr.strip() or res.returncode}")
    return res.stdout


def namespaces() -> list[str]:
    """The names of the network namespaces on this host (``ip netns list``)."""
    res = _ip("netns", "list", check=False)
    return [line.split()[0] for line in res.stdout.splitlines() if line.strip()]


def unavailable() -> str | None:
    """Why namespaces cannot be used here (not root, no ``ip``/``tc``, ``ip netns add``
    refused), or ``None`` when they can."""
    if os.name != "posix" or not sys.platform.startswith("linux"):
        return "network namespaces need Linux"
    if os.geteuid() != 0:
        return f"network namespaces need root (CAP_NET_ADMIN); running as uid {os.geteuid()}"
    for tool in ("ip", "tc"):
        if shutil.which(tool) is None:
            return f"{tool!r} (iproute2) is not installed"
    probe = f"{PREFIX}{os.getpid()}x{uuid.uuid4().hex[:6]}-probe"
    res = _ip("netns", "add", probe, check=False)
    if res.returncode != 0:
        return f"'ip netns add' failed: {res.stderr.strip() or res.returncode}"
    _ip("netns", "del", probe, check=False)
    return None


def cleanup(prefix: str | None = None) -> list[str]:
    """Delete the namespaces named ``prefix...``; without a prefix, those left by
    :class:`Net`\\ s of processes that no longer run. Returns the names deleted."""
    gone = []
    for name in namespaces():
        if prefix is not None:
            if not name.startswith(prefix):
                continue
        else:
            m = _NAME.match(name)
            if m is None or _pid_alive(int(m.group(1))):
                continue
        if _ip("netns", "del", name, check=False).returncode == 0:
            gone.append(name)
    return gone


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


@dataclass(frozen=True)
class Topology:
    """A federation's shape: ``sites[i]`` factories behind site router ``s<i>``.

    Rates are in Mbit/s (``None``: unshaped), each applied in both directions of its links:
    ``uplink_mbit`` between each site router and the hub, ``factory_mbit`` between each factory
    and its site router, ``server_mbit`` between the server and the hub. ``shaper`` is the
    ``tc`` qdisc that shapes them. ``router_lease_ms`` is the zenoh lease of the routers'
    sessions (zenoh's default: 10000), the time after which a silent link is dropped.
    """

    sites: tuple[int, ...] = (2, 2)
    uplink_mbit: float | None = None
    factory_mbit: float | None = None
    server_mbit: float | None = None
    shaper: Literal["tbf", "htb"] = "tbf"
    router_lease_ms: int | None = None

    def __post_init__(self) -> None:
        if not self.sites or any(n < 0 for n in self.sites):
            raise ValueError(f"sites must be factory counts >= 0, got {self.sites!r}")
        if len(self.sites) > 50 or sum(self.sites) > 200:
            raise ValueError("at most 50 sites and 200 factories")
        for rate in (self.uplink_mbit, self.factory_mbit, self.server_mbit):
            if rate is not None and not rate > 0:
                raise ValueError(f"link rates must be > 0 Mbit/s, got {rate!r}")
        if self.shaper not in ("tbf", "htb"):
            raise ValueError(f"shaper must be tbf or htb, got {self.shaper!r}")

    def links(self) -> list[Link]:
        """Every link, upper node first, numbered from 1 in a fixed order."""
        out = [Link("server", "hub", 1, self.server_mbit)]
        for i, n in enumerate(self.sites):
            out.append(Link(f"s{i}", "hub", len(out) + 1, self.uplink_mbit))
            out += [Link(f"s{i}f{j}", f"s{i}", len(out) + 1 + j, self.factory_mbit)
                    for j in range(n)]
        return out

    @property
    def factories(self) -> list[str]:
        return [f"s{i}f{j}" for i, n in enumerate(self.sites) for j in range(n)]

    @property
    def site_names(self) -> list[str]:
        return [f"s{i}" for i in range(len(self.sites))]


@dataclass(frozen=True)
class Link:
    """The veth pair between ``node`` and the node above it, ``up``.

    Its addresses are ``10.231.<index>.1`` (the upper end, named ``node`` there) and
    ``10.231.<index>.2`` (the lower end, named ``uplink``)."""

    node: str
    up: str
    index: int
    mbit: float | None = None

    @property
    def upper_addr(self) -> str:
        return f"10.231.{self.index}.1"

    @property
    def lower_addr(self) -> str:
        return f"10.231.{self.index}.2"

    def ends(self) -> tuple[tuple[str, str], tuple[str, str]]:
        """``(node, device)`` of the upper and the lower end."""
        return (self.up, self.node), (self.node, "uplink")


def _shape(ns: str, dev: str, mbit: float, shaper: str) -> None:
    rate = f"{mbit * 1000:.0f}kbit"
    # burst: at least one jiffy's worth at 250 Hz and a few full-size packets
    burst = max(int(mbit * 1e6 / 8 / 250), 32 * 1514)
    if shaper == "tbf":
        _tc(ns, "qdisc", "replace", "dev", dev, "root", "tbf", "rate", rate,
            "burst", str(burst), "latency", "200ms")
    else:
        _tc(ns, "qdisc", "replace", "dev", dev, "root", "handle", "1:", "htb", "default", "10")
        _tc(ns, "class", "replace", "dev", dev, "parent", "1:", "classid", "1:10", "htb",
            "rate", rate, "ceil", rate, "burst", str(burst))


class Net:
    """One :class:`Topology` built in network namespaces, and the processes running in them.

    Args:
        workdir: where the logs (``logs/<name>.log``) and the router configs go.
        topology: what to build.
        env: extra environment of the processes (e.g. ``PYTHONPATH``).
        federation: the federation name (key prefix) of the server and the clients.
        zenoh: zenoh config keys (``"transport/link/tx/lease": 3000``) for every session it
            starts: routers, server and clients.
    """

    def __init__(
        self,
        workdir: str | Path,
        topology: Topology,
        *,
        env: dict[str, str] | None = None,
        federation: str = "default",
        python: str = sys.executable,
        zenoh: Mapping[str, Any] | None = None,
    ) -> None:
        self.zenoh = dict(zenoh or {})
        # the launcher keeps the logs, the environment and the processes; only where each
        # process runs differs
        self.fed = Federation(workdir, federation=federation, env=env, python=python)
        self.workdir = self.fed.workdir
        self.topology = topology
        self.federation = federation
        self.prefix = f"{PREFIX}{os.getpid()}x{uuid.uuid4().hex[:6]}-"
        self.links = {link.node: link for link in topology.links()}
        self.procs: dict[str, Proc] = self.fed.procs
        self.server: Proc | None = None
        self._built = False
        self._finalizer = weakref.finalize(self, _teardown, self.prefix, self.procs)
        atexit.register(self._finalizer)

    # ------------------------------------------------------------------ building

    @property
    def factories(self) -> list[str]:
        return self.topology.factories

    @property
    def sites(self) -> list[str]:
        return self.topology.site_names

    def ns(self, node: str) -> str:
        """The namespace of ``node`` (``server``, ``hub``, ``s0``, ``s0f1``, ...)."""
        if node != "hub" and node not in self.links:
            raise KeyError(f"no node {node!r} in this topology")
        return self.prefix + node

    def build(self) -> Net:
        """Make the namespaces, links, addresses and shaping; on failure remove what was made."""
        if self._built:
            return self
        cleanup()  # namespaces left by runs that were killed
        try:
            for node in ["hub", *self.links]:
                ns = self.ns(node)
                _ip("netns", "add", ns)
                _ip("-n", ns, "link", "set", "lo", "up")
            for link in self.links.values():
                (up_ns, up_dev), (lo_ns, lo_dev) = link.ends()
                # made inside the upper namespace, its peer moved straight to the lower one
                _ip("-n", self.ns(up_ns), "link", "add", up_dev, "type", "veth",
                    "peer", "name", lo_dev, "netns", self.ns(lo_ns))
                for (ns, dev), addr in (((up_ns, up_dev), link.upper_addr),
                                        ((lo_ns, lo_dev), link.lower_addr)):
                    _ip("-n", self.ns(ns), "addr", "add", f"{addr}/24", "dev", dev)
                    _ip("-n", self.ns(ns), "link", "set", dev, "up")
                    if link.mbit is not None:
                        _shape(self.ns(ns), dev, link.mbit, self.topology.shaper)
        except BaseException:
            cleanup(self.prefix)
            raise
        self._built = True
        return self

    def route(self) -> None:
        """Make the tree one IP network, for programs that connect straight to the server
        (Flower's gRPC clients): the hub and site routers forward packets, every node below the
        hub sends what is not on its own links up its uplink, and the hub sends each factory's
        subnet down its site's link. zenoh's routers do not need this: they relay messages."""
        for node in ["hub", *self.sites]:
            subprocess.run(["ip", "netns", "exec", self.ns(node), "sysctl", "-qw",
                            "net.ipv4.ip_forward=1"], check=True, capture_output=True, timeout=15)
        for link in self.links.values():
            _ip("-n", self.ns(link.node), "route", "replace", "default", "via", link.upper_addr)
            if link.up != "hub" and link.up in self.links:  # a factory below a site router
                via = self.links[link.up].lower_addr
                _ip("-n", self.ns("hub"), "route", "replace", f"10.231.{link.index}.0/24",
                    "via", via)

    def counters(self, node: str) -> tuple[int, int]:
        """Bytes sent and received so far by ``node``'s end of its uplink."""
        res = _ip("-n", self.ns(node), "-j", "-s", "link", "show", "dev", "uplink")
        stats = json.loads(res.stdout)[0]["stats64"]
        return int(stats["tx"]["bytes"]), int(stats["rx"]["bytes"])

    def qdisc(self, node: str) -> str:
        """``tc qdisc show`` of both ends of ``node``'s uplink."""
        return "".join(_tc(self.ns(ns), "qdisc", "show", "dev", dev)
                       for ns, dev in self.links[node].ends())

    # ------------------------------------------------------------------ links

    def cut(self, node: str) -> None:
        """Take ``node``'s uplink down (both ends): nothing passes until :meth:`restore`."""
        for ns, dev in self.links[node].ends():
            _ip("-n", self.ns(ns), "link", "set", dev, "down")

    def restore(self, node: str) -> None:
        """Bring ``node``'s uplink back up (both ends, same addresses and shaping)."""
        for ns, dev in self.links[node].ends():
            _ip("-n", self.ns(ns), "link", "set", dev, "up")

    def endpoint(self, node: str) -> str:
        """Where ``node`` connects to: its uplink's upper address, on :data:`PORT`."""
        return f"tcp/{self.links[node].upper_addr}:{PORT}"

    def listen(self, router: str) -> list[str]:
        """The endpoints router ``router`` (``hub`` or a site) listens on: one per link below."""
        return [f"tcp/{link.upper_addr}:{PORT}"
                for link in self.links.values() if link.up == router]

    # ------------------------------------------------------------------ processes

    def spawn(self, name: str, node: str, args: Sequence[str]) -> Proc:
        """Start ``python args...`` in ``node``'s namespace, its output in ``logs/<name>.log``."""
        if not self._built:
            self.build()
        return self.fed.spawn(name, args, wrap=["ip", "netns", "exec", self.ns(node)])

    def _router_config(self) -> list[str]:
        # the namespaces share the host's /dev/shm: zenoh's shared-memory transport would pass
        # payloads between them by reference, past the links; each namespace stands for a host
        keys: dict[str, Any] = {"transport/shared_memory/enabled": False, **self.zenoh}
        if self.topology.router_lease_ms is not None:
            keys["transport/link/tx/lease"] = int(self.topology.router_lease_ms)
        return ["--config", str(self._config_file("router.json5", keys))]

    def _session_config(self) -> list[str]:
        """``--config`` of the server and the clients, when :attr:`zenoh` has keys for them."""
        if not self.zenoh:
            return []
        return ["--config", str(self._config_file("session.json5", self.zenoh))]

    def _config_file(self, name: str, keys: Mapping[str, Any]) -> Path:
        conf: dict[str, Any] = {}
        for key, value in keys.items():
            *parents, leaf = key.split("/")
            node = conf
            for part in parents:
                node = node.setdefault(part, {})
            node[leaf] = value
        path = self.workdir / name
        path.write_text(json.dumps(conf))
        return path

    def start_router(self, node: str, *, timeout: float = 30.0) -> Proc:
        """Start ``kcfed-router`` at ``hub`` or site ``node`` and wait (bounded) until it is up;
        a site router connects to the hub. The process is named after the node."""
        args = ["-m", "kcfed.cli.router", *self._router_config()]
        for ep in self.listen(node):
            args += ["--listen", ep]
        if node != "hub":
            args += ["--connect", self.endpoint(node)]
        old = self.procs.get(node)
        seen = len(old.output()) if old is not None else 0  # a restart appends to the log
        proc = self.spawn(node, node, args)
        deadline = time.monotonic() + timeout
        while " up; listening on " not in proc.output()[seen:]:
            if not proc.alive():
                raise LaunchError(f"router {node} exited: {proc.output()[-1500:]}")
            if time.monotonic() > deadline:
                raise LaunchError(f"router {node} not up after {timeout:g} s")
            time.sleep(0.05)
        return proc

    def start_routers(self) -> None:
        """The hub router, then every site router."""
        self.start_router("hub")
        for site in self.sites:
            self.start_router(site)

    def start_server(
        self,
        *,
        strategy: str = "fedavg",
        rounds: int = 5,
        min_clients: int = 2,
        state: str | Path | None = None,
        round_timeout: float = 120.0,
        join_timeout: float = 120.0,
        extra: Sequence[str] = (),
        name: str = "server",
    ) -> Proc:
        """Start ``kcfed-server`` in the server's namespace, a zenoh client of the hub."""
        state = Path(state).resolve() if state is not None else self.workdir / "server-state"
        args = server_argv(
            ["--mode", "client", "--connect", self.endpoint("server")],
            federation=self.federation, strategy=strategy, rounds=rounds,
            min_clients=min_clients, state=state, round_timeout=round_timeout,
            join_timeout=join_timeout,  # no shared memory: no shortcut past the links
            extra=["--no-shm", *self._session_config(), *extra],
        )
        self.server = self.spawn(name, "server", args)
        return self.server

    def start_factory(
        self,
        node: str,
        *,
        app: str | None = None,
        data: str | Path | None = None,
        join_timeout: float = 60.0,
        extra: Sequence[str] = (),
        name: str | None = None,
    ) -> Proc:
        """Start ``kcfed-client --id node`` in factory ``node``'s namespace, connected to its
        site router (``name``: the process's name, default ``node``)."""
        if node not in self.factories:
            raise KeyError(f"no factory {node!r} in this topology")
        args = client_argv(node, self.endpoint(node), federation=self.federation, data=data,
                           app=app, join_timeout=join_timeout,
                           extra=["--no-shm", *self._session_config(), *extra])
        return self.spawn(name or node, node, args)

    def wait_server(self, timeout: float) -> int:
        """Wait for the server to finish; a non-zero exit raises :class:`LaunchError`."""
        self.fed.server = self.server
        return self.fed.wait_server(timeout)

    # ------------------------------------------------------------------ teardown

    def close(self) -> None:
        """Stop every process by PID (factories, then routers and the server), then delete
        every namespace with this net's prefix."""
        self._finalizer()
        atexit.unregister(self._finalizer)

    def __enter__(self) -> Net:
        return self.build()

    def __exit__(self, *exc: object) -> None:
        self.close()


def _teardown(prefix: str, procs: dict[str, Proc]) -> None:
    order = sorted(procs.values(), key=lambda p: p.name in ("server", "hub") or
                   re.fullmatch(r"s\d+", p.name) is not None)
    for p in order:
        try:
            p.stop()
        except Exception as exc:  # keep stopping the others
            log.warning("could not stop %s (pid %d): %r", p.name, p.pid, exc)
    with contextlib.suppress(Exception):
        cleanup(prefix)
