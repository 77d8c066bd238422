"""The live dashboard: its feed from the engine, its HTTP rules, and the page in headless Chromium
over a real federation (server and clients as processes over zenoh on loopback)."""

from __future__ import annotations

import json
import os
import shutil
import signal
import time
import urllib.error
import urllib.request
from pathlib import Path

import numpy as np
import pytest
from test_report import silent, toy

from kcfed.launch import Federation, free_port
from kcfed.server import MemoryTransport, RoundEngine
from kcfed.server.dashboard import LiveStatus, parse_address, start_dashboard
from kcfed.server.registry import BaseModelRegistry
from kcfed.server.report import build_report
from kcfed.server.strategy import FedAvg, KCFed

CHROMIUM, CHROMEDRIVER = "/usr/bin/chromium", "/usr/bin/chromedriver"
SCREENSHOTS = os.environ.get("KCFED_SCREENSHOTS")  # e.g. docs/screenshots: keep the PNGs


def _get(url: str, headers: dict | None = None, method: str = "GET") -> tuple[int, dict, bytes]:
    req = urllib.request.Request(url, headers=headers or {}, method=method)
    try:
        with urllib.request.urlopen(req, timeout=5) as r:
            return r.status, dict(r.headers), r.read()
    except urllib.error.HTTPError as e:
        return e.code, dict(e.headers), e.read()
    except OSError:  # not listening yet
        return 0, {}, b""


def _wait(pred, timeout: float, what: str):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = pred()
        if value:
            return value
        time.sleep(0.2)
    raise AssertionError(f"timed out after {timeout} s waiting for {what}")


# ------------------------------------------------------------------------- feed and HTTP


def test_engine_feeds_the_live_status() -> None:
    t = MemoryTransport()
    for cid, target in (("p1", 2.0), ("p2", 2.1), ("g1", 4.0), ("g2", 4.2), ("r1", 2.9)):
        t.add_client(cid, toy(cid, target))
    t.add_client("mute", silent)
    live = LiveStatus(federation="test")
    snaps: list[dict] = []

    def monitor(s: dict) -> None:
        snaps.append(s)
        live.on_engine(s)

    strategy = KCFed(patience=10, threshold_rule="loo", evaluate_every=1)
    strategy.set_base_models({"P2": {"w": np.full(3, 2.0, np.float32)},
                              "G2": {"w": np.full(3, 4.0, np.float32)}}, {})
    eng = RoundEngine(strategy, t, num_rounds=2, min_clients=6, round_timeout=0.3,
                      join_timeout=2, on_record=live.on_record, monitor=monitor)
    t.inject("p1", b"garbage")
    eng.run()
    phases = {s["phase"] for s in snaps}
    assert {"evaluate", "fit", "aggregating"} <= phases
    assert any(s["deadline"] and s["phase"] == "fit" for s in snaps)
    assert any(s["ready"] == ["g1", "g2", "mute", "p1", "p2", "r1"] for s in snaps)
    status = live.to_json()
    json.dumps(status, allow_nan=False)  # what the endpoint serves
    clients = {c["id"]: c for c in status["clients"]}
    assert set(clients) == {"p1", "p2", "g1", "g2", "r1", "mute"}
    assert clients["p1"]["cluster"] == "P2" and clients["g1"]["cluster"] == "G2"
    assert clients["r1"]["tag"] == 0 and clients["p1"]["tag"] == 1
    assert set(clients["p1"]["base_accuracy"]) == {"P2", "G2"}
    assert [r["round"] for r in status["rounds"]] == [1, 2]
    assert set(status["clusters"]) == {"P2", "G2"}
    assert status["failures"]["timeout"] >= 2 and status["rejections"] == {"not_msgpack": 1}
    assert status["finished"] and status["server"]["num_rounds"] == 2
    assert any("round 2 done" in e["text"] for e in status["events"])
    # a client whose liveliness token goes away is shown offline, with an event
    live.on_engine({**snaps[-1], "alive": ["g1", "g2", "mute", "p2", "r1"]})
    after = {c["id"]: c for c in live.to_json()["clients"]}
    assert after["p1"]["online"] is False and after["g1"]["online"] is True
    assert "client p1 left" in live.to_json()["events"][0]["text"]


def test_a_failing_monitor_does_not_stop_the_federation() -> None:
    t = MemoryTransport()
    t.add_client("a", toy("a", 1.0))

    def broken(s: dict) -> None:
        raise RuntimeError("boom")

    strategy = FedAvg()
    strategy.set_initial_parameters({"w": np.zeros(3, np.float32)})
    eng = RoundEngine(strategy, t, num_rounds=2, min_clients=1, round_timeout=0.3,
                      join_timeout=1, monitor=broken)
    eng.run()
    assert eng.monitor is None and eng.current_round == 2


def test_http_read_only_token_and_host_rules() -> None:
    live = LiveStatus()
    live.on_engine({"alive": ["a"], "ready": ["a"], "round": 1, "num_rounds": 3})
    dash = start_dashboard("127.0.0.1:0", live, token="s3cret")
    try:
        base = dash.url
        status, headers, body = _get(base)
        assert status == 200 and b"dashboard.js" in body
        assert "script-src 'self'" in headers["Content-Security-Policy"]
        assert headers["Cache-Control"] == "no-store"
        assert _get(base + "dashboard.js")[0] == 200 and _get(base + "dashboard.css")[0] == 200
        assert _get(base + "api/status")[0] == 401
        assert _get(base + "api/status", {"Authorization": "Bearer wrong"})[0] == 401
        status, _, body = _get(base + "api/status", {"Authorization": "Bearer s3cret"})
        assert status == 200 and json.loads(body)["clients"][0]["id"] == "a"
        assert _get(base + "api/status?token=s3cret")[0] == 200
        for method in ("POST", "PUT", "DELETE"):
            status, headers, _ = _get(base + "api/status?token=s3cret", method=method)
            assert status == 405 and headers["Allow"] == "GET, HEAD"
        assert _get(base + "../etc/passwd")[0] == 404
        # DNS rebinding: a loopback dashboard answers only to loopback host names
        assert _get(base + "api/status?token=s3cret", {"Host": "evil.example:80"})[0] == 403
        port = dash.port
        assert _get(f"http://localhost:{port}/api/status?token=s3cret")[0] == 200
    finally:
        dash.close()
    with pytest.raises(ValueError, match="give a token"):
        start_dashboard("0.0.0.0:0", live)
    assert parse_address("127.0.0.1:8080") == ("127.0.0.1", 8080)
    assert parse_address("[::1]:9") == ("::1", 9) and parse_address("8080") == ("127.0.0.1", 8080)
    with pytest.raises(ValueError, match="HOST:PORT"):
        parse_address("localhost:http")


def test_server_cli_refuses_a_public_dashboard_without_token(tmp_path: Path) -> None:
    from typer.testing import CliRunner

    from kcfed.server.cli import app

    res = CliRunner().invoke(app, ["--dashboard", "0.0.0.0:0", "--rounds", "1"])
    assert res.exit_code == 2 and "give a token" in res.output


# ------------------------------------------------------------------------- in the browser


@pytest.fixture
def browser(tmp_path: Path):
    """Headless Chromium driven by selenium (Debian's chromium and chromium-driver)."""
    missing = [p for p in (CHROMIUM, CHROMEDRIVER) if not shutil.which(p)]
    try:
        from selenium import webdriver
        from selenium.webdriver.chrome.service import Service
    except ImportError:
        missing.append("selenium (pip)")
    if missing:
        why = f"browser tests need {', '.join(missing)} (.ci/run installs them)"
        if os.environ.get("CI") == "true":
            pytest.fail(why)
        pytest.skip(why)
    opts = webdriver.ChromeOptions()
    opts.binary_location = CHROMIUM
    for flag in ("--headless", "--no-sandbox", "--disable-gpu", "--disable-quic",
                 "--no-first-run", "--disable-background-networking",
                 "--disable-component-update", "--disable-sync", "--disable-dev-shm-usage",
                 f"--user-data-dir={tmp_path / 'chromium-profile'}", "--window-size=1150,960"):
        opts.add_argument(flag)
    driver = webdriver.Chrome(service=Service(CHROMEDRIVER), options=opts)
    driver.set_page_load_timeout(30)
    try:
        yield driver
    finally:
        driver.quit()


def _shot(driver, tmp_path: Path, name: str) -> Path:
    out = Path(SCREENSHOTS) if SCREENSHOTS else tmp_path
    out.mkdir(parents=True, exist_ok=True)
    path = out / name
    assert driver.save_screenshot(str(path))
    if SCREENSHOTS:  # kept in the repository: make them small (a 128-colour palette)
        from PIL import Image

        with Image.open(path) as img:
            small = img.convert("RGB").quantize(colors=128, dither=Image.Dither.NONE)
        small.save(path, optimize=True)
    return path


def _rows(driver) -> dict[str, str]:
    """Client id → ``data-online`` of each row of the clients table (read in one script: the
    page redraws its rows, so element handles go stale)."""
    return dict(driver.execute_script(
        "return [...document.querySelectorAll('#clients tbody tr')]"
        ".map(r => [r.dataset.client, r.dataset.online])"))


def _text(driver, element_id: str) -> str:
    return driver.execute_script(f"return document.getElementById('{element_id}').textContent")


def _attr(driver, element_id: str, name: str) -> str:
    return driver.execute_script(
        f"return document.getElementById('{element_id}').getAttribute('{name}')")


@pytest.mark.slow
def test_dashboard_in_chromium_follows_a_real_federation(fed: Federation, browser,
                                                          tmp_path: Path) -> None:
    from selenium.webdriver.common.by import By

    state = tmp_path / "state"
    reg = BaseModelRegistry(state / "base-models")
    reg.add("P2", {"w": np.full(1000, 2.0, np.float32)}, {"origin": "prior", "task": "P2"})
    reg.add("G2", {"w": np.full(1000, 4.0, np.float32)}, {"origin": "prior", "task": "G2"})
    port = free_port()
    fed.start_server(strategy="kcfed", rounds=12, min_clients=3, state=state, round_timeout=60,
                     join_timeout=60,
                     extra=["--dashboard", f"127.0.0.1:{port}", "--dashboard-token", "tok",
                            "--strategy-arg", "threshold_rule=loo",
                            "--strategy-arg", "evaluate_every=1",
                            "--strategy-arg", "patience=20"])
    clients = (("p2-a", 2.0), ("p1-a", 2.2), ("g2-a", 4.0), ("g1-a", 3.9), ("r1-a", 2.95))
    for name, target in clients:
        fed.start_client(name, app="apps:make_client",
                         extra=["--app-arg", f"target={target}", "--app-arg", "delay=0.8"])
    url = f"http://127.0.0.1:{port}/?token=tok"
    _wait(lambda: _get(url)[0] == 200, 30, "the dashboard to answer")
    browser.get(url)
    # the page shows the clients of the federation, online, with their clusters
    _wait(lambda: set(_rows(browser)) == {n for n, _ in clients}
          and set(_rows(browser).values()) == {"true"}, 60, "all five clients online")
    def completed() -> int:
        return int(_attr(browser, "round", "data-completed") or 0)

    _wait(lambda: completed() >= 2, 60, "two rounds")
    _wait(lambda: "Tag 0" in _text(browser, "clusters"), 30, "the new task flagged")
    clusters = _text(browser, "clusters")
    assert "P2:" in clusters and "G2:" in clusters and "Tag 0" in clusters, clusters
    # it updates when a round ends: one more point per cluster (round 1 may have started with
    # min_clients=3 of the five, one cluster short, so count from here, not from round 1)
    def progress() -> tuple[int, int]:
        done, points = browser.execute_script(
            "const r = document.getElementById('round'), c = document.getElementById('chart');"
            "return [r.getAttribute('data-completed'), c.getAttribute('data-points')];")
        return int(done or 0), int(points or 0)

    done, before = progress()
    _wait(lambda: progress()[0] > done, 30, "a round to end")
    now, points = progress()
    assert points >= before + 2 * (now - done), (done, before, now, points,
                                                 _text(browser, "events"))
    assert _text(browser, "state") == "running"
    # between two rounds (aggregating, SCM) there is no deadline: wait for the next one's
    _wait(lambda: "deadline in" in _text(browser, "deadline"), 30, "a round's deadline shown")
    # ...and when a client is killed (SIGKILL by PID): its liveliness token goes away
    fed.procs["g1-a"].signal(signal.SIGKILL)
    _wait(lambda: _rows(browser).get("g1-a") == "false", 30, "g1-a shown offline")
    assert "client g1-a left" in _text(browser, "events")
    _wait(lambda: "disconnected" in _text(browser, "failures"), 30, "the failure counted")
    _wait(lambda: completed() > now, 30, "the next round")
    shot = _shot(browser, tmp_path, "dashboard.png")
    assert shot.stat().st_size > 10_000
    # without the token the page says so and shows no data
    browser.get(f"http://127.0.0.1:{port}/")
    _wait(lambda: _text(browser, "state") == "unreachable", 10, "the 401 shown")
    assert "token" in _text(browser, "updated")
    assert not _rows(browser)
    fed.wait_server(timeout=120)
    # the report of the same state folder renders in the browser too
    report = build_report(state, tmp_path / "report.html")
    browser.set_window_size(1150, 2300)
    browser.get(report.as_uri())
    body = browser.find_element(By.TAG_NAME, "body").text
    assert "acc on P2" in body and "r1-a" in body and "disconnected" in body
    imgs = browser.find_elements(By.TAG_NAME, "img")
    assert len(imgs) == 3 and all(int(i.get_attribute("naturalWidth")) > 100 for i in imgs)
    _shot(browser, tmp_path, "report.png")


@pytest.mark.slow
def test_the_page_shows_the_epsilon_each_client_spent(browser) -> None:
    from test_dp import DP, Mover, _run

    from kcfed.privacy.accountant import epsilon
    from kcfed.server.strategy.dp import DPStrategy

    live = LiveStatus(federation="dp")
    _run(DPStrategy(FedAvg(evaluate_every=0), DP), {"a": Mover(1.0), "b": Mover(2.0)},
         rounds=2, on_record=live.on_record)
    server = start_dashboard("127.0.0.1:0", live)
    try:
        browser.get(server.url)
        want = [f"{epsilon([(1.0, 2)], 1e-5):.3f}"] * 2

        def cells() -> list[str]:
            return browser.execute_script(
                "return [...document.querySelectorAll('#clients td.epsilon')]"
                ".map(t => t.textContent)")

        _wait(lambda: cells() == want, 30, f"the epsilon column to show {want}")
        assert browser.execute_script("return document.getElementById('eps-head').hidden") \
            is False
        assert browser.execute_script("return document.getElementById('dp-epsilon').hidden")
    finally:
        server.close()
