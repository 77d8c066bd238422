"""The files in deploy/: valid zenoh configs, the example ACL in sync with its generator."""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

import pytest

from kcfed.protocol.acl import acl_config
from kcfed.protocol.security import load_acl_file

DEPLOY = Path(__file__).resolve().parent.parent / "deploy"
ACL = acl_config(["factory1", "factory2"], server_subject=["server", "hub", "site1", "site2"])


@pytest.mark.parametrize("name", ["server", "client", "router-hub", "router-spoke"])
def test_configs_are_valid_zenoh_configs(name: str) -> None:
    import zenoh

    conf = zenoh.Config.from_file(str(DEPLOY / f"{name}.json5"))
    assert json.loads(conf.get_json("scouting/multicast/enabled")) is False
    assert json.loads(conf.get_json("transport/link/tls/enable_mtls")) is True
    if name != "client":
        assert load_acl_file(DEPLOY / f"{name}.json5") == ACL


def test_example_acl_is_what_the_generator_writes() -> None:
    assert load_acl_file(DEPLOY / "acl.json5") == ACL


def test_no_private_key_is_tracked() -> None:
    tracked = subprocess.run(["git", "ls-files", "deploy"], capture_output=True, text=True,
                             cwd=DEPLOY.parent, check=True).stdout.split()
    assert not [f for f in tracked if f.endswith((".key", ".pem"))], tracked
    for f in tracked:
        assert "PRIVATE KEY-----" not in (DEPLOY.parent / f).read_text(errors="replace"), f
