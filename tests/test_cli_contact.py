"""First contact with the CLIs: help that shows every default, ids that do not collide, --app from
the current directory, one-line errors for a garbage file, no pybullet banner."""

from __future__ import annotations

import os
import re
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import typer
import typer.main
from typer.testing import CliRunner

from kcfed.cli.router import app as router_app
from kcfed.client.app import default_client_id
from kcfed.client.cli import app as client_app
from kcfed.client.cli import import_app
from kcfed.data.cli import app as data_app
from kcfed.errors import DataError
from kcfed.experiments.cli import app as experiment_app
from kcfed.server.cli import app as server_app
from kcfed.sim.cli import app as sim_app

TESTS = Path(__file__).resolve().parent
APPS = {"kcfed-server": server_app, "kcfed-client": client_app, "kcfed-router": router_app,
        "kcfed-sim": sim_app, "kcfed-experiment": experiment_app, "kcfed-data": data_app}
runner = CliRunner()


def _commands(cmd: Any, path: list[str]) -> Iterator[tuple[list[str], Any]]:
    yield path, cmd
    for name, sub in sorted(getattr(cmd, "commands", {}).items()):
        yield from _commands(sub, [*path, name])


def _flat(text: str) -> str:
    return " ".join(text.split())


def _every_command() -> list[tuple[str, list[str]]]:
    return [(prog, path) for prog, app in APPS.items()
            for path, _ in _commands(typer.main.get_command(app), [])]


def test_the_walk_reaches_every_subcommand() -> None:
    names = {(prog, " ".join(path)) for prog, path in _every_command()}
    for expected in [("kcfed-server", ""), ("kcfed-server", "base add"),
                     ("kcfed-server", "report"), ("kcfed-client", "history"),
                     ("kcfed-client", "diagnose"), ("kcfed-client", "export"),
                     ("kcfed-client", "train-base"), ("kcfed-sim", "generate"),
                     ("kcfed-sim", "federation"), ("kcfed-router", "acl"),
                     ("kcfed-experiment", "")]:
        assert expected in names, sorted(names)


@pytest.mark.parametrize(("prog", "path"), _every_command(),
                         ids=lambda v: v if isinstance(v, str) else " ".join(v) or "-")
def test_help_shows_every_option_with_its_default(prog: str, path: list[str]) -> None:
    cmd = typer.main.get_command(APPS[prog])
    for name in path:
        cmd = cmd.commands[name]
    r = runner.invoke(APPS[prog], [*path, "--help"], prog_name=prog, terminal_width=100)
    assert r.exit_code == 0, r.output
    shown = _flat(r.output)
    assert not re.search(r"\s\.(\s|$)", shown), shown  # what is left when markup ate a default
    ctx = typer.Context(cmd, info_name=prog)
    for param in cmd.params:
        record = param.get_help_record(ctx)
        if record is None:
            continue
        _, text = record
        # nothing of it dropped on the way (compared without the line breaks of its wrapping)
        assert "".join(text.split()) in "".join(shown.split()), (param.name, text)
        if "[default:" in (param.help or ""):
            assert "[default:" in text, (param.name, text)
        has_default = param.default not in (None, False, [], ()) and not callable(param.default)
        if has_default and getattr(param, "show_default", True) is not False:
            assert "[default: " in text, (param.name, text)


def test_generate_has_a_cache_switch_that_reads_as_english() -> None:
    r = runner.invoke(sim_app, ["generate", "--help"], terminal_width=100)
    assert "--cache / --no-cache" in r.output and "[default: cache]" in _flat(r.output)
    assert "no-no-cache" not in r.output


@pytest.mark.parametrize("args", [["kcfed.sim.cli", "--help"],
                                  ["kcfed.sim.cli", "generate", "--help"],
                                  ["kcfed.experiments.cli", "--help"]])
def test_no_pybullet_banner(args: list[str]) -> None:
    r = subprocess.run([sys.executable, "-m", *args], capture_output=True, text=True, timeout=120,
                       stdin=subprocess.DEVNULL)
    assert r.returncode == 0, r.stderr
    assert "pybullet build time" not in r.stdout + r.stderr
    assert r.stdout.startswith("Usage: ")


def test_default_ids_of_same_named_folders_differ_and_are_stable(tmp_path: Path,
                                                                 monkeypatch: pytest.MonkeyPatch
                                                                 ) -> None:
    monkeypatch.setattr("socket.gethostname", lambda: "vm")
    a, b = tmp_path / "siteA" / "f", tmp_path / "siteB" / "f"
    ida, idb = default_client_id(folder=a), default_client_id(folder=b)
    assert ida != idb
    assert re.fullmatch(r"vm-f-[0-9a-f]{6}", ida), ida
    monkeypatch.chdir(tmp_path / ".")
    assert default_client_id(folder=Path("siteA") / "f") == ida  # the resolved path counts
    assert default_client_id(folder=a) == ida
    long = default_client_id(folder=tmp_path / ("x" * 80))
    assert len(long) == 64 and re.fullmatch(r"vm-x+-[0-9a-f]{6}", long), long
    assert default_client_id("client") == "vm-client"


def test_a_fleet_with_duplicate_ids_is_one_line(tmp_path: Path) -> None:
    f = tmp_path / "f"
    f.mkdir()
    r = runner.invoke(client_app, ["--app", "apps:make_client", "--data", str(f),
                                   "--data", str(f)])
    assert r.exit_code == 2
    assert r.output.strip().splitlines() == [
        f"error: client ids must be distinct: {default_client_id(folder=f)!r} for both {f} and"
        f" {f} (--data given twice)"]
    g = tmp_path / "g"
    g.mkdir()
    r = runner.invoke(client_app, ["--app", "apps:make_client", "--data", str(f), "--id", "x",
                                   "--data", str(g), "--id", "x"])
    assert r.exit_code == 2
    assert r.output.strip().splitlines() == [
        f"error: client ids must be distinct: 'x' for both {f} and {g} (--id)"]


def test_app_is_imported_from_the_current_directory(tmp_path: Path,
                                                    monkeypatch: pytest.MonkeyPatch) -> None:
    pkg = tmp_path / "mypkg_contact"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("")
    (pkg / "client.py").write_text("def make():\n    return 'built'\n")
    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(sys, "path", [p for p in sys.path if p not in ("", str(tmp_path))])
    monkeypatch.delitem(sys.modules, "mypkg_contact", raising=False)
    monkeypatch.delitem(sys.modules, "mypkg_contact.client", raising=False)
    assert import_app("mypkg_contact.client:make")() == "built"
    assert sys.path[0] == str(tmp_path)


def test_an_unimportable_app_is_one_line(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.chdir(tmp_path)
    r = runner.invoke(client_app, ["--app", "nope_contact_mod:make"])
    assert r.exit_code == 2
    assert r.output.strip().splitlines() == [
        "error: --app 'nope_contact_mod:make': cannot import it (No module named"
        " 'nope_contact_mod')"]


def _garbage(path: Path) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(b"this is not an npz file\n")
    return path


def test_a_garbage_npz_is_one_line_naming_the_file_and_never_advises_allow_pickle(
    tmp_path: Path,
) -> None:
    from kcfed.data import load_factory, write_synthetic_factory
    from kcfed.nn.checkpoint import load_model

    folder = write_synthetic_factory(tmp_path / "factory", runs_per_state=2)
    bad = _garbage(sorted((folder / "runs" / "normal").glob("*.npz"))[0])
    with pytest.raises(DataError) as err:
        load_factory(folder)
    assert str(bad) in str(err.value) and "\n" not in str(err.value)
    assert "allow_pickle" not in str(err.value) and "pickle.load" not in str(err.value)
    with pytest.raises(DataError) as err:
        load_model(bad)
    assert str(bad) in str(err.value) and "allow_pickle" not in str(err.value)
    np.savez(tmp_path / "objects.npz", data=np.array([{"a": 1}], dtype=object))
    with pytest.raises(DataError) as err:
        load_model(tmp_path / "objects.npz")
    assert "allow_pickle" not in str(err.value)


def test_the_cli_says_one_line_for_a_garbage_model(tmp_path: Path) -> None:
    bad = _garbage(tmp_path / "model.npz")
    env = {**os.environ, "PYTHONPATH": str(TESTS)}
    r = subprocess.run([sys.executable, "-m", "kcfed.client.cli", "diagnose", "--model",
                        str(bad), str(bad)], capture_output=True, text=True, timeout=120,
                       env=env, stdin=subprocess.DEVNULL)
    assert r.returncode == 1
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"error: {bad}: cannot read model file: ")
    assert "allow_pickle" not in r.stderr


def test_base_add_of_a_garbage_model_is_one_line_without_allow_pickle(tmp_path: Path) -> None:
    from typer.testing import CliRunner

    from kcfed.server.cli import app

    bad = _garbage(tmp_path / "model.npz")
    r = CliRunner().invoke(app, ["base", "add", "P2", str(bad), "--registry",
                                 str(tmp_path / "reg")])
    assert r.exit_code == 1
    out = r.output.strip().splitlines()
    assert out == [f"error: cannot read model file {bad}: not a NumPy .npz/.npy file of plain"
                   " arrays (kcfed never loads pickled data)"], out


@pytest.mark.parametrize(("flag", "value", "why"), [
    ("--listen", "127.0.0.1:7447", "has no protocol"),
    ("--connect", "http://127.0.0.1:7447", "is a URL"),
])
def test_the_server_checks_its_endpoints_before_opening_zenoh(flag: str, value: str,
                                                               why: str) -> None:
    from typer.testing import CliRunner

    from kcfed.server.cli import app

    r = CliRunner().invoke(app, [flag, value, "--rounds", "1", "--no-progress"])
    assert r.exit_code == 2
    (line,) = r.output.strip().splitlines()
    assert line.startswith(f"error: {flag}: endpoint {value!r} {why}")
