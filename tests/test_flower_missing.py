"""Without flwr installed, a Flower strategy or app is one line that says to install it.

flwr is optional (only ``kcfed/flower/`` imports it); these run whether or not it is installed:
a ``sitecustomize`` makes it unimportable in the child processes.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent

_BLOCK = '''
import sys

class _NoFlwr:
    def find_spec(self, name, path=None, target=None):
        if name.partition(".")[0] == "flwr":
            raise ModuleNotFoundError(f"No module named {name!r}", name=name)
        return None

sys.meta_path.insert(0, _NoFlwr())
'''


@pytest.fixture
def env(tmp_path: Path) -> dict[str, str]:
    block = tmp_path / "block"
    block.mkdir()
    (block / "sitecustomize.py").write_text(_BLOCK)
    (tmp_path / "myflower.py").write_text(
        "def client_fn(context):\n    raise AssertionError('never called')\n")
    return {**os.environ, "PYTHONPATH": os.pathsep.join(filter(None, [
        str(block), str(ROOT), os.environ.get("PYTHONPATH", "")]))}


@pytest.mark.parametrize(("cli", "args", "message"), [
    ("kcfed.server.cli", ["--strategy", "flwr:FedProx", "--strategy-arg", "proximal_mu=0.1"],
     "error: --strategy flwr:FedProx: install flwr 1.42 (pip install 'flwr==1.42.*')"),
    ("kcfed.client.cli", ["--app", "myflower:client_fn", "--connect", "tcp/127.0.0.1:9"],
     "error: --app 'myflower:client_fn' is a Flower app: install flwr 1.42"),
])
def test_a_flower_spec_without_flwr_is_one_line(tmp_path, env, cli, args, message) -> None:
    out = subprocess.run([sys.executable, "-m", cli, *args], env=env, cwd=tmp_path,
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 1, out.stderr
    assert message in out.stderr, out.stderr
    assert "Traceback" not in out.stderr
