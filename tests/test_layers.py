"""The layers of ``docs/design.md`` hold: at import time in a fresh interpreter, and in the source.

Two checks. A module imported alone, in a new interpreter, loads only the kcfed layers and the
heavy third-party modules (zenoh, torch, pybullet, matplotlib) listed for it in :data:`FRESH`.
And every ``import`` in ``kcfed/`` (at module level, in a function, under ``TYPE_CHECKING``)
points only where :data:`MAY_IMPORT` allows: down the list of layers, never up or sideways.
"""

from __future__ import annotations

import ast
import importlib
import json
import os
import re
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
KCFED = ROOT / "kcfed"
HEAVY = ("zenoh", "torch", "pybullet", "matplotlib", "flwr")

UTILITIES = frozenset({"errors", "buffers", "atomic", "malloc", "ratelog", "_lazy", "_plot"})
"""Top-level modules any layer may import; they import only each other and numpy."""


def layer(module: str) -> str:
    """The layer of a kcfed module: ``kcfed.server.strategy.fedavg`` -> ``server.strategy``,
    ``kcfed.protocol.codec`` -> ``protocol``, ``kcfed.errors`` -> ``errors``, ``kcfed`` itself
    -> ``kcfed``."""
    parts = module.split(".")[1:]
    if not parts:
        return "kcfed"
    if parts[:2] in (["server", "strategy"], ["data", "cli"]):
        return ".".join(parts[:2])
    return parts[0]


# ------------------------------------------------------------------- fresh interpreters

FRESH: dict[str, tuple[set[str], set[str]]] = {
    # module imported alone: (kcfed layers it may load, heavy modules it may load)
    "kcfed.errors": ({"errors"}, set()),
    "kcfed.protocol": (set(), set()),
    "kcfed.protocol.codec": ({"protocol", "errors", "buffers"}, set()),
    "kcfed.protocol.transport": ({"protocol", "errors", "buffers"}, set()),
    "kcfed.protocol.zenoh_transport": ({"protocol", "errors", "buffers"}, {"zenoh"}),
    "kcfed.protocol.ros2": ({"protocol", "errors"}, set()),
    "kcfed.server": ({"server"}, set()),
    "kcfed.server.strategy": ({"server", "server.strategy", "errors", "buffers"}, set()),
    "kcfed.server.engine": ({"server", "server.strategy", "protocol"} | UTILITIES, set()),
    "kcfed.server.memory": ({"server", "protocol", "errors", "buffers"}, set()),
    "kcfed.server.app": ({"server", "server.strategy", "protocol"} | UTILITIES, {"zenoh"}),
    "kcfed.data": ({"data", "errors", "atomic"}, set()),
    "kcfed.data.importers": ({"data", "errors", "atomic"}, set()),
    "kcfed.data.cli": ({"data", "cli", "errors", "atomic"}, set()),
    "kcfed.nn": ({"nn", "data", "errors", "atomic"}, {"torch"}),
    "kcfed.client": ({"client"}, set()),
    "kcfed.client.api": ({"client", "buffers"}, set()),
    "kcfed.client.runtime": ({"client", "protocol"} | UTILITIES, set()),
    "kcfed.client.app": ({"client", "protocol"} | UTILITIES, set()),
    "kcfed.client.fault": ({"client", "protocol", "nn", "data"} | UTILITIES, {"torch"}),
    "kcfed.launch": ({"errors"}, set()),
    "kcfed.privacy": (set(), set()),
    "kcfed.privacy.ledger": ({"privacy", "errors", "buffers", "atomic"}, set()),
    "kcfed.sim": (set(), set()),
    "kcfed.sim.demo": ({"launch", "errors"}, set()),
    "kcfed.cli.router": ({"cli", "errors"}, set()),
    "kcfed.sim.cli": (set(), set()),
    "kcfed.flower": ({"flower", "errors"}, set()),
    "kcfed.flower.client": ({"flower", "errors"}, {"flwr"}),
    "kcfed.flower.server": ({"flower", "server", "server.strategy", "errors", "buffers"},
                            {"flwr"}),
}
"""What a ``from kcfed.x import name`` costs: ``kcfed.server.strategy`` is numpy only (no zenoh,
no engine), the transport interfaces and the round engine load no zenoh (only the zenoh
transports do), ``kcfed.client.app`` loads zenoh when ``run_client`` is called, not at import;
``kcfed-sim --help`` needs no pybullet."""

_LOADED = (
    "import importlib, json, sys; importlib.import_module(sys.argv[1]); "
    "print(json.dumps(sorted(sys.modules)))"
)


def loaded(module: str) -> list[str]:
    """Every module in ``sys.modules`` after importing ``module`` in a new interpreter."""
    out = subprocess.run([sys.executable, "-c", _LOADED, module], capture_output=True, text=True,
                         timeout=120, cwd=ROOT)
    assert out.returncode == 0, out.stderr
    return list(json.loads(out.stdout))


@pytest.mark.parametrize("module", sorted(FRESH))
def test_a_module_imported_alone_loads_only_its_layers(module: str) -> None:
    layers, heavy = FRESH[module]
    if "flwr" in heavy:
        pytest.importorskip("flwr")  # optional: kcfed/flower/ only
    mods = loaded(module)
    extra = sorted(m for m in mods if m.startswith("kcfed.")
                   and layer(m) not in layers | {"kcfed", "_lazy", layer(module)})
    assert not extra, f"import {module} loads {extra}"
    heavy_loaded = {m.partition(".")[0] for m in mods} & set(HEAVY)
    assert heavy_loaded <= heavy, f"import {module} loads {sorted(heavy_loaded - heavy)}"


# ------------------------------------------------------------------------- the source

MAY_IMPORT: dict[str, set[str]] = {
    # layer: the other kcfed layers its modules may import
    **{u: set(UTILITIES) for u in UTILITIES},
    "protocol": {"errors", "buffers", "_lazy"},
    "data": {"errors", "atomic"},
    "data.cli": {"data", "cli", "protocol"} | UTILITIES,
    "nn": {"data", "errors", "atomic"},
    "privacy": {"errors", "buffers", "atomic", "_lazy"},
    "server.strategy": {"errors", "buffers", "privacy"},
    "server": {"server.strategy", "protocol", "cli", "privacy", "flower"} | UTILITIES,
    "client": {"protocol", "nn", "data", "cli", "privacy", "flower"} | UTILITIES,
    "flower": {"server.strategy"} | UTILITIES,
    "cli": {"protocol"} | UTILITIES,
    "launch": {"server", "data"} | UTILITIES,
    "sim": {"launch", "data", "nn", "cli"} | UTILITIES,
    "experiments": {"launch", "sim", "server", "data", "cli"} | UTILITIES,
}
"""Down the list, never up: ``protocol`` imports no other kcfed package but the utilities;
``nn`` and ``data`` know nothing of the network; strategies see no protocol and no server;
``server`` and ``client`` never import each other (what they share is ``protocol``)."""

HEAVY_IN: dict[str, set[str]] = {
    "zenoh": {"protocol"},
    "torch": {"nn", "client", "sim"},
    "pybullet": {"sim"},
    "pybullet_data": {"sim"},
    "flwr": {"flower"},
}
"""The layers that may import each heavy module (``protocol`` is the only one that imports zenoh;
torch stays out of ``protocol``, ``data``, ``server`` and the strategies; flwr, an optional
extra, is imported only in ``flower``, which the CLIs of ``server`` and ``client`` import when
given a Flower strategy or app)."""


def _modules() -> Iterator[tuple[str, Path]]:
    for path in sorted(KCFED.rglob("*.py")):
        parts = list(path.relative_to(ROOT).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts.pop()
        yield ".".join(parts), path


def _is_module(name: str) -> bool:
    path = ROOT.joinpath(*name.split("."))
    return path.with_suffix(".py").is_file() or (path / "__init__.py").is_file()


def imports(path: Path) -> Iterator[tuple[int, str]]:
    """``(line, module)`` of every import in ``path``; ``from kcfed.x import y`` gives
    ``kcfed.x.y`` when ``y`` is a module, else ``kcfed.x``."""
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            for alias in node.names:
                yield node.lineno, alias.name
        elif isinstance(node, ast.ImportFrom):
            assert node.level == 0, f"{path}:{node.lineno}: relative import"
            assert node.module is not None
            for alias in node.names:
                full = f"{node.module}.{alias.name}"
                yield node.lineno, full if _is_module(full) else node.module


def test_every_import_in_kcfed_points_down_the_layers() -> None:
    wrong = []
    for module, path in _modules():
        own = layer(module)
        for line, target in imports(path):
            where = f"{path.relative_to(ROOT)}:{line}: {own} imports {target}"
            top = target.partition(".")[0]
            if top == "kcfed":
                other = layer(target)
                if other not in {own, "kcfed"} and other not in MAY_IMPORT[own]:
                    wrong.append(where)
            elif top in HEAVY_IN and own not in HEAVY_IN[top]:
                wrong.append(where)
    assert not wrong, "\n".join(wrong)


def test_every_layer_has_its_rule() -> None:
    layers = {layer(m) for m, _ in _modules()} - {"kcfed"}
    assert layers <= set(MAY_IMPORT), sorted(layers - set(MAY_IMPORT))


def test_the_layer_check_sees_an_upward_import(tmp_path: Path) -> None:
    bad = tmp_path / "strategy.py"
    bad.write_text("def f():\n    from kcfed.protocol.transport import Event\n    import zenoh\n")
    assert list(imports(bad)) == [(2, "kcfed.protocol.transport"), (3, "zenoh")]
    assert layer("kcfed.protocol.transport") not in MAY_IMPORT["server.strategy"]


# ------------------------------------------------------------------------ lazy packages

def _lazy_packages() -> list[str]:
    return sorted(m for m, p in _modules()
                  if p.name == "__init__.py" and "lazy_exports(" in p.read_text())


def _exported(path: Path) -> tuple[dict[str, str], set[str]]:
    """``name -> module`` of the kcfed imports at the top of ``path`` (eager or under
    ``if TYPE_CHECKING:``), and the names under ``TYPE_CHECKING`` (served on first use)."""
    names: dict[str, str] = {}
    lazy: set[str] = set()
    for node in ast.parse(path.read_text()).body:
        deferred = isinstance(node, ast.If) and isinstance(node.test, ast.Name) \
            and node.test.id == "TYPE_CHECKING"
        for imp in node.body if isinstance(node, ast.If) else [node]:
            if isinstance(imp, ast.ImportFrom) and imp.module and imp.module != "kcfed._lazy" \
                    and imp.module.startswith("kcfed."):
                got = {a.asname or a.name: imp.module for a in imp.names}
                names.update(got)
                if deferred:
                    lazy |= set(got)
    return names, lazy


def test_lazy_packages_are_the_ones_that_need_it() -> None:
    assert {"kcfed.protocol", "kcfed.server", "kcfed.client"} <= set(_lazy_packages())


@pytest.mark.parametrize("package", _lazy_packages())
def test_a_lazy_package_exports_what_it_declares(package: str) -> None:
    """``__all__`` and the package's imports (eager, or under ``TYPE_CHECKING`` for mypy and
    readers and served on first use) are one list, each the object of its module."""
    if package == "kcfed.sim":
        pytest.importorskip("pybullet")
    path = ROOT.joinpath(*package.split(".")) / "__init__.py"
    declared, lazy = _exported(path)
    # a name served on first use must not be a submodule's too: once the submodule is imported,
    # the import system binds its name in the package and the object is never served
    assert not [n for n in lazy if _is_module(f"{package}.{n}")]
    mod = importlib.import_module(package)
    assert sorted(declared) == sorted(mod.__all__)
    assert set(mod.__all__) <= set(dir(mod))
    for name, source in declared.items():
        assert getattr(mod, name) is getattr(importlib.import_module(source), name), name
    with pytest.raises(AttributeError, match="no attribute 'nope'"):
        mod.nope  # noqa: B018


# ------------------------------------------------------------------------ without pybullet

SIMULATOR_TESTS = {"test_sim.py", "test_stations.py", "test_demo_cli.py", "test_experiments.py",
                   "test_kcfed_e2e.py"}
"""The test modules that need pybullet (``pytest.importorskip("pybullet")`` at their top)."""

_BLOCK = '''
import sys

class _NoPybullet:
    """Makes pybullet unimportable, as on a machine without it."""

    def find_spec(self, name, path=None, target=None):
        if name.partition(".")[0] in ("pybullet", "pybullet_data"):
            raise ModuleNotFoundError(f"No module named {name!r}", name=name)
        return None

sys.meta_path.insert(0, _NoPybullet())
'''


def test_without_pybullet_only_the_simulator_tests_are_skipped(tmp_path: Path) -> None:
    block = tmp_path / "block"
    block.mkdir()
    (block / "sitecustomize.py").write_text(_BLOCK)
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(filter(None, [
        str(block), str(ROOT), os.environ.get("PYTHONPATH", "")]))}
    check = subprocess.run([sys.executable, "-c", "import pybullet"], env=env, cwd=ROOT,
                           capture_output=True, text=True, timeout=60)
    assert "No module named 'pybullet'" in check.stderr  # the blocker works
    out = subprocess.run(
        [sys.executable, "-m", "pytest", "--collect-only", "-q", "-rs", "-p", "no:cacheprovider",
         "-m", "not slow", "tests/"],
        env=env, cwd=ROOT, capture_output=True, text=True, timeout=300,
    )
    assert out.returncode == 0, out.stdout[-3000:] + out.stderr[-3000:]
    assert "error" not in out.stdout.lower().split("short test summary")[-1], out.stdout[-3000:]
    skipped = set(re.findall(r"^SKIPPED \[\d+\] tests/(test_\w+\.py):\d+: could not import "
                             r"'pybullet'", out.stdout, re.M))
    assert skipped == SIMULATOR_TESTS, out.stdout[-3000:]
    assert "tests/test_layers.py::" in out.stdout  # the rest is collected
