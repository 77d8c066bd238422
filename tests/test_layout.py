"""The federation's data layout: a client whose data has other channels or another sample rate is
refused at hello (``layout``), with the difference named, instead of averaging models trained on
other inputs."""

from __future__ import annotations

import json
import logging
import shutil
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from conftest import read_metrics
from test_duplicate_id import Adder, Feed, Spy, _engine

from kcfed.client import handle_task
from kcfed.client.runtime import ClientLoop, RefusedError, client_layout
from kcfed.data.format import CHANNELS, MANIFEST_NAME
from kcfed.launch import Federation
from kcfed.protocol import encode
from kcfed.protocol.messages import (
    KCFED_LAYOUT,
    LAYOUT_MISMATCH,
    DataLayout,
    ErrorMsg,
    Hello,
    Welcome,
)
from kcfed.protocol.transport import Event
from kcfed.server.cli import parse_data_layout

I1, I2 = "1111aaaa1111aaaa", "2222bbbb2222bbbb"


def test_kcfeds_layout_is_the_factory_folder_format() -> None:
    assert KCFED_LAYOUT.channels == CHANNELS and KCFED_LAYOUT.sample_rate_hz == 120.0
    assert KCFED_LAYOUT.describe() == "12 channels (q1..tau6) at 120 Hz"


@pytest.mark.parametrize(("other", "said"), [
    ({"sample_rate_hz": 250.0}, "sample rate 250 Hz, the federation's is 120 Hz"),
    ({"channels": CHANNELS[:6]}, "6 channels, the federation's has 12"),
    ({"channels": CHANNELS[6:] + CHANNELS[:6]}, "channel 1 is 'tau1', the federation's is 'q1'"),
])
def test_the_difference_is_named(other: dict[str, Any], said: str) -> None:
    layout = KCFED_LAYOUT.model_copy(update=other)
    assert KCFED_LAYOUT.difference(layout) == said
    assert KCFED_LAYOUT.difference(DataLayout(channels=CHANNELS, sample_rate_hz=120)) is None


@pytest.mark.parametrize("bad", [
    {"channels": (), "sample_rate_hz": 120}, {"channels": ("a", "a"), "sample_rate_hz": 120},
    {"channels": ("a",), "sample_rate_hz": 0}, {"channels": ("a",), "sample_rate_hz": "inf"},
    {"channels": ("",), "sample_rate_hz": 1}])
def test_a_bad_layout_is_refused_by_the_schema(bad: dict[str, Any]) -> None:
    with pytest.raises(ValueError):
        DataLayout(**bad)


def test_the_server_flag() -> None:
    assert parse_data_layout("kcfed") == KCFED_LAYOUT
    assert parse_data_layout("ANY") is None
    assert parse_data_layout("q1, q2,tau1@250") == DataLayout(channels=("q1", "q2", "tau1"),
                                                              sample_rate_hz=250)
    for bad in ("q1,q2", "@120", "q1@fast", "q1@-3", "q1,q1@120"):
        with pytest.raises(ValueError, match=r"--data-layout|expected|repeat"):
            parse_data_layout(bad)


def test_a_client_says_its_layout_through_data_layout() -> None:
    class WithLayout(Adder):
        def data_layout(self) -> dict[str, Any]:
            return {"channels": ["a", "b"], "sample_rate_hz": 50}

    class Wrong(Adder):
        def data_layout(self) -> Any:
            return {"channels": "ab"}

    assert client_layout(Adder()) is None
    assert client_layout(WithLayout()) == DataLayout(channels=("a", "b"), sample_rate_hz=50)
    with pytest.raises(TypeError, match=r"data_layout\(\) must return"):
        client_layout(Wrong())
    feed = Feed([])
    loop = ClientLoop(WithLayout(), feed, "a", join_timeout=5, hello_interval=0.01)
    feed.events.append(Event("message", key="task", message=ErrorMsg(
        client_id="a", code=LAYOUT_MISMATCH, instance=loop.instance, message="other data")))
    with pytest.raises(RefusedError, match=r"\(layout\): other data") as info:
        loop.run()
    assert info.value.code == LAYOUT_MISMATCH
    assert feed.hellos[0].layout == DataLayout(channels=("a", "b"), sample_rate_hz=50)


def test_the_engine_refuses_another_layout_once_and_runs_with_the_others(
        caplog: pytest.LogCaptureFixture) -> None:
    t = Spy()
    t.add_client("ok", lambda task: handle_task(Adder(), task, "ok"), instance=I1)
    t.add_client("plain", lambda task: handle_task(Adder(), task, "plain"))  # says no layout
    fast = KCFED_LAYOUT.model_copy(update={"sample_rate_hz": 500.0})
    t.inject("ok", encode(Hello(client_id="ok", instance=I1, layout=KCFED_LAYOUT)))
    t.add_client("fast", lambda task: handle_task(Adder(), task, "fast"))
    for _ in range(2):  # it repeats its hello until it hears the refusal
        t.inject("fast", encode(Hello(client_id="fast", instance=I2, layout=fast)))
    eng = _engine(t, data_layout=KCFED_LAYOUT)
    with caplog.at_level(logging.WARNING, logger="kcfed.server.engine"):
        models = eng.run()
    np.testing.assert_allclose(models["global"]["w"], 2.0)
    errors = [e for e in t.of(ErrorMsg) if e.code == LAYOUT_MISMATCH]
    assert {(e.client_id, e.instance) for e in errors} == {("fast", I2)} and len(errors) == 2
    assert "sample rate 500 Hz, the federation's is 120 Hz" in errors[0].message
    assert eng.rejections[LAYOUT_MISMATCH] == 1
    assert sum(f"({LAYOUT_MISMATCH})" in r.getMessage() for r in caplog.records) == 1
    # the hello without a layout of "fast" (add_client's) made it ready; its refused hellos
    # came from another process (I2), so only the others ran every round
    assert {w.client_id for w in t.of(Welcome)} >= {"ok", "plain"}
    unchecked = _engine(Spy(), data_layout=None)
    assert unchecked.data_layout is None


def _with_rate(folder: Path, rate: float) -> Path:
    manifest = folder / MANIFEST_NAME
    raw = json.loads(manifest.read_text())
    raw["sample_rate_hz"] = rate
    manifest.write_text(json.dumps(raw))
    return folder


@pytest.mark.slow
def test_over_zenoh_a_client_recorded_at_another_rate_is_refused(
        fed: Federation, factory: Path, tmp_path: Path) -> None:
    good = Path(shutil.copytree(factory, tmp_path / "good"))
    fast = _with_rate(Path(shutil.copytree(factory, tmp_path / "fast")), 250.0)
    state = tmp_path / "state"
    fed.start_server(rounds=1, min_clients=1, state=state, round_timeout=120, join_timeout=60)
    refused = fed.start_client("fast", data=fast)
    rc = refused.wait(90)
    out = refused.output()
    assert rc == 1, out
    errors = [x for x in out.splitlines() if x.startswith("error:")]
    assert len(errors) == 1, out
    assert LAYOUT_MISMATCH in errors[0] and "sample rate 250 Hz" in errors[0], out
    assert "Traceback" not in out
    ok = fed.start_client("good", data=good)
    fed.wait_server(timeout=180)
    assert ok.wait(60) == 0, ok.output()
    rounds = [r for r in read_metrics(state) if r["event"] == "round"]
    assert [set(r["fit_clients"]) for r in rounds] == [{"good"}]
    server_log = fed.server.output() if fed.server else ""
    assert sum("refused client fast (layout)" in x for x in server_log.splitlines()) == 1
