"""The live dashboard: a read-only web page of what the server knows while a federation runs.

``kcfed-server ... --dashboard 127.0.0.1:8080`` starts a small HTTP server (the standard
library's ``http.server`` in a daemon thread) next to the round engine. Two feeds, both called
on the engine's thread, fill one :class:`LiveStatus`:

- the engine's ``monitor`` snapshots (:meth:`kcfed.server.engine.RoundEngine.snapshot`):
  clients online (their zenoh liveliness tokens) and ready (said hello), the current round,
  its phase and deadline, the clients it still waits for, failures and rejected messages by
  reason;
- the metrics records (``on_record``, the same ones ``metrics.jsonl`` gets; read as
  :mod:`kcfed.server.records`), digested by :func:`kcfed.server.report.round_summary`:
  accuracy per cluster and per client, SCM clusters and Tags, new base models, and the
  differential-privacy epsilon spent (each client's own ledger, ``dp_epsilon`` in its fit
  metrics, and the server's ``dp/epsilon`` under ``--dp placement=server``).

The page (``dashboard_static/``: HTML, CSS and vanilla JavaScript, no outside resources) polls
``GET /api/status`` every second. Nothing else is served: no recordings, no model arrays, only
what clients sent as metrics and what the server saw of them.

Safety: only ``GET``/``HEAD`` (anything else is ``405``); bound to loopback by default, and a
non-loopback address is refused without a token. With ``token`` set, ``/api/*`` needs
``Authorization: Bearer <token>`` (the page passes on the ``?token=`` it was opened with);
static files carry no data and are served without it. A loopback-bound dashboard also checks the
``Host`` header (so a web page elsewhere cannot read it through DNS rebinding). Responses carry
a strict ``Content-Security-Policy``, ``no-store`` and ``no-referrer``.
"""

from __future__ import annotations

import collections
import hmac
import ipaddress
import json
import logging
import threading
import time
from collections.abc import Mapping
from http import HTTPStatus
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from importlib import resources
from typing import Any
from urllib.parse import urlsplit

from kcfed.server.records import EndRecord, FinalRecord, RoundRecord, StartRecord, parse_record
from kcfed.server.report import round_summary

__all__ = ["DashboardServer", "LiveStatus", "is_loopback", "parse_address", "start_dashboard"]

log = logging.getLogger(__name__)

_STATIC = {
    "/": ("index.html", "text/html; charset=utf-8"),
    "/index.html": ("index.html", "text/html; charset=utf-8"),
    "/dashboard.js": ("dashboard.js", "text/javascript; charset=utf-8"),
    "/dashboard.css": ("dashboard.css", "text/css; charset=utf-8"),
}
_CSP = ("default-src 'none'; script-src 'self'; style-src 'self'; connect-src 'self'; "
        "img-src 'self' data:; base-uri 'none'; form-action 'none'; frame-ancestors 'none'")
MAX_ROUNDS = 1000
MAX_EVENTS = 60


def is_loopback(host: str) -> bool:
    """Whether ``host`` is a loopback address (``localhost`` counts)."""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return False


def parse_address(text: str) -> tuple[str, int]:
    """``"127.0.0.1:8080"``, ``"[::1]:8080"``, ``":8080"`` (loopback) or ``"8080"`` →
    ``(host, port)``; ``ValueError`` with the expected form otherwise."""
    host, sep, port = text.rpartition(":")
    if not sep:
        host, port = "", text
    host = host.strip("[]") or "127.0.0.1"
    if not port.isdigit() or not 0 <= int(port) <= 65535:
        raise ValueError(f"expected HOST:PORT (e.g. 127.0.0.1:8080), got {text!r}")
    return host, int(port)


class LiveStatus:
    """What the dashboard shows, assembled from the engine's feeds; safe across threads."""

    def __init__(self, *, federation: str = "default") -> None:
        self.federation = federation
        self._lock = threading.Lock()
        self._engine: dict[str, Any] = {}
        self._rounds: collections.deque[dict[str, Any]] = collections.deque(maxlen=MAX_ROUNDS)
        self._events: collections.deque[dict[str, Any]] = collections.deque(maxlen=MAX_EVENTS)
        self._clients: dict[str, dict[str, Any]] = {}
        self._finished = False
        self._start: StartRecord | None = None
        self._new_base: list[str] = []
        self._dp_epsilon: float | None = None
        self._version = 0

    def _event(self, text: str, kind: str = "info") -> None:
        self._events.append({"time": time.time(), "kind": kind, "text": text})

    def _client(self, cid: str) -> dict[str, Any]:
        return self._clients.setdefault(cid, {"id": cid, "first_seen": time.time()})

    # -- feeds (the engine's thread) ---------------------------------------------------------
    def on_engine(self, snap: Mapping[str, Any]) -> None:
        """A :meth:`RoundEngine.snapshot`."""
        with self._lock:
            before = set(self._engine.get("alive", ()))
            now = set(snap.get("alive", ()))
            for cid in sorted(now - before):
                self._client(cid)["online_since"] = snap.get("time")
                self._event(f"client {cid} online", "join")
            for cid in sorted(before - now):
                self._client(cid)["left_at"] = snap.get("time")
                self._event(f"client {cid} left (liveliness token gone)", "leave")
            for cid in snap.get("ready", ()):
                self._client(cid)
            old_fail = self._engine.get("failures", {})
            for reason, n in snap.get("failures", {}).items():
                if n > old_fail.get(reason, 0):
                    self._event(f"failure: {reason} (+{n - old_fail.get(reason, 0)})", "failure")
            self._engine = dict(snap)
            self._version += 1

    def on_record(self, record: Mapping[str, Any]) -> None:
        """A metrics record (``start``, ``round``, ``final``, ``end``), as JSON."""
        rec = parse_record(record)
        with self._lock:
            if isinstance(rec, StartRecord):
                self._start = rec
                self._finished = False
                self._event(f"server started ({rec.strategy}), from round {rec.start_round}")
            elif isinstance(rec, RoundRecord):
                s = round_summary(rec)
                self._rounds.append(s)
                for cid, model in s["client_model"].items():
                    c = self._client(cid)
                    c["cluster"], c["last_round"] = model, s["round"]
                for cid, acc in s["client_accuracy"].items():
                    self._client(cid)["accuracy"] = acc
                for cid, best in s["client_best"].items():
                    self._client(cid)["best"] = best
                for cid, eps in s["client_epsilon"].items():
                    self._client(cid)["epsilon"] = eps  # its ledger's total: it only grows
                if s["dp_epsilon"] is not None:
                    self._dp_epsilon = s["dp_epsilon"]
                for cid, row in s["scm"].items():
                    c = self._client(cid)
                    c["cluster"], c["tag"] = row.get("cluster"), row.get("tag")
                    c["base_accuracy"] = row.get("acc", {})
                    self._event(f"SCM: {cid} → cluster {row.get('cluster')}, Tag "
                                f"{row.get('tag')}", "scm")
                accs = ", ".join(f"{m} {v:.3f}" for m, v in s["accuracy"].items()
                                 if v is not None)
                self._event(f"round {s['round']} done in {s['duration_s']} s"
                            + (f": {accs}" if accs else ""), "round")
                self._new_base += s["new_base_models"]
            elif isinstance(rec, FinalRecord):
                self._new_base += rec.new_base_models
                if rec.new_base_models:
                    self._event(f"KAM: new base models {', '.join(rec.new_base_models)}", "scm")
            elif isinstance(rec, EndRecord):
                self._finished = True
                self._event(f"federation ended after round {rec.round}")
            self._version += 1

    # -- reading (HTTP threads) --------------------------------------------------------------
    def to_json(self) -> dict[str, Any]:
        with self._lock:
            eng = dict(self._engine)
            alive, ready = set(eng.get("alive", ())), set(eng.get("ready", ()))
            pending = set(eng.get("pending", ()))
            clients = []
            for cid, c in sorted(self._clients.items()):
                clients.append({**c, "online": cid in alive, "ready": cid in ready,
                                "pending": cid in pending})
            clusters: dict[str, list[list[float]]] = {}
            for r in self._rounds:
                for model, acc in r["accuracy"].items():
                    if acc is not None:
                        clusters.setdefault(model, []).append([r["round"], acc])
            return {
                "version": self._version,
                "now": time.time(),
                "federation": self.federation,
                "finished": self._finished,
                "server": {k: eng.get(k) for k in ("server_id", "strategy", "state", "phase",
                                                   "round", "num_rounds", "min_clients",
                                                   "round_timeout", "deadline")},
                "strategy": (self._start and self._start.strategy) or eng.get("strategy"),
                "clients": clients,
                "rounds": [{k: r[k] for k in ("round", "time", "duration_s", "num_clients",
                                              "accuracy", "failures", "rejections",
                                              "dp_epsilon")}
                           for r in self._rounds],
                "dp_epsilon": self._dp_epsilon,
                "clusters": clusters,
                "failures": eng.get("failures", {}),
                "rejections": eng.get("rejections", {}),
                "new_base_models": list(self._new_base),
                "events": list(self._events)[::-1],
            }


def _static(name: str) -> bytes:
    return (resources.files("kcfed.server") / "dashboard_static" / name).read_bytes()


class _Handler(BaseHTTPRequestHandler):
    server: DashboardServer
    server_version = "kcfed-dashboard"
    sys_version = ""

    def log_message(self, format: str, *args: Any) -> None:
        log.debug("dashboard %s: " + format, self.address_string(), *args)

    def _send(self, status: int, body: bytes, ctype: str, extra: Mapping[str, str] = {}) -> None:
        self.send_response(status)
        self.send_header("Content-Type", ctype)
        self.send_header("Content-Length", str(len(body)))
        self.send_header("Cache-Control", "no-store")
        self.send_header("X-Content-Type-Options", "nosniff")
        self.send_header("Referrer-Policy", "no-referrer")
        self.send_header("Content-Security-Policy", _CSP)
        for k, v in extra.items():
            self.send_header(k, v)
        self.end_headers()
        if self.command != "HEAD":
            self.wfile.write(body)

    def _error(self, status: HTTPStatus, text: str, extra: Mapping[str, str] = {}) -> None:
        body = json.dumps({"error": text}).encode()
        self._send(status, body, "application/json", extra)

    def _host_ok(self) -> bool:
        if not self.server.check_host:
            return True
        host = (self.headers.get("Host") or "").lower()
        return host in self.server.allowed_hosts

    def _authorised(self, query: str) -> bool:
        token = self.server.token
        if token is None:
            return True
        auth = self.headers.get("Authorization", "")
        given = auth[7:] if auth.startswith("Bearer ") else ""
        if not given:
            for part in query.split("&"):
                if part.startswith("token="):
                    given = part[6:]
        return hmac.compare_digest(given.encode(), token.encode())

    def do_GET(self) -> None:
        url = urlsplit(self.path)
        if not self._host_ok():
            self._error(HTTPStatus.FORBIDDEN, "unexpected Host header")
            return
        if url.path in _STATIC:
            name, ctype = _STATIC[url.path]
            self._send(HTTPStatus.OK, _static(name), ctype)
        elif url.path == "/api/status":
            if not self._authorised(url.query):
                self._error(HTTPStatus.UNAUTHORIZED, "token required",
                            {"WWW-Authenticate": 'Bearer realm="kcfed"'})
                return
            body = json.dumps(self.server.status.to_json(), allow_nan=False,
                              default=str).encode()
            self._send(HTTPStatus.OK, body, "application/json")
        else:
            self._error(HTTPStatus.NOT_FOUND, "not found")

    do_HEAD = do_GET  # noqa: N815 (http.server's method names)

    def _read_only(self) -> None:
        self._error(HTTPStatus.METHOD_NOT_ALLOWED, "the dashboard is read-only",
                    {"Allow": "GET, HEAD"})

    do_POST = do_PUT = do_DELETE = do_PATCH = do_OPTIONS = _read_only  # noqa: N815


class DashboardServer(ThreadingHTTPServer):
    """The HTTP server; :func:`start_dashboard` makes one and serves it in a daemon thread."""

    daemon_threads = True
    allow_reuse_address = True

    def __init__(self, host: str, port: int, status: LiveStatus, token: str | None) -> None:
        import socket

        if ":" in host:
            self.address_family = socket.AF_INET6
        super().__init__((host, port), _Handler)
        self.status = status
        self.token = token or None
        self.host = host
        self.port = int(self.server_address[1])
        self.check_host = is_loopback(host)
        names = ("127.0.0.1", "localhost", "[::1]", host if ":" not in host else f"[{host}]")
        self.allowed_hosts = {f"{n}:{self.port}" for n in names}
        self._thread: threading.Thread | None = None

    @property
    def url(self) -> str:
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"http://{host}:{self.port}/"

    def start(self) -> DashboardServer:
        self._thread = threading.Thread(target=self.serve_forever, name="kcfed-dashboard",
                                        kwargs={"poll_interval": 0.2}, daemon=True)
        self._thread.start()
        return self

    def close(self) -> None:
        self.shutdown()
        self.server_close()
        if self._thread is not None:
            self._thread.join(timeout=5)


def start_dashboard(
    address: str | tuple[str, int],
    status: LiveStatus,
    *,
    token: str | None = None,
    allow_public: bool = False,
) -> DashboardServer:
    """Serve ``status`` at ``address`` (``"HOST:PORT"`` or a tuple) in a daemon thread.

    A non-loopback ``HOST`` needs a ``token`` (``ValueError`` otherwise) unless ``allow_public``.
    """
    host, port = parse_address(address) if isinstance(address, str) else address
    if not is_loopback(host) and not token and not allow_public:
        raise ValueError(
            f"the dashboard on {host} (not loopback) would be readable by anyone who can reach"
            " it: give a token (--dashboard-token), or bind 127.0.0.1"
        )
    server = DashboardServer(host, port, status, token).start()
    log.info("dashboard on %s%s", server.url, " (token required)" if token else "")
    return server
