"""kcfed.malloc: large freed buffers are reused instead of faulted in again each round."""

from __future__ import annotations

import os
import platform
import subprocess
import sys

import pytest

GLIBC = platform.system() == "Linux" and platform.libc_ver()[0] == "glibc"

# 30 "rounds", each holding three 22 MB buffers at once (a client's received frame, its writable
# copy and its delta, for the big benchmark model) and writing every page, then freeing them;
# prints the minor page faults that took. With glibc's defaults the freed heap top is trimmed
# (more than twice the dynamic mmap threshold is free), so every round faults its pages again.
_FAULTS = """
import resource, sys
from kcfed import malloc
ok = malloc.tune() if sys.argv[1] == "tune" else None
n = 22 * 1024 * 1024
def round_():
    bufs = [bytearray(n) for _ in range(3)]
    for b in bufs:
        b[::4096] = bytes(len(b[::4096]))
round_()  # the first round faults in either way
before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
for i in range(30):
    round_()
print(ok, resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before)
"""


def _run(mode: str, **env: str) -> tuple[str, int]:
    out = subprocess.run(
        [sys.executable, "-c", _FAULTS, mode], capture_output=True, text=True, timeout=60,
        env={**os.environ, **env}, check=True,
    ).stdout.split()
    return out[0], int(out[1])


@pytest.mark.skipif(not GLIBC, reason="mallopt is glibc's")
def test_tuned_process_reuses_freed_buffers() -> None:
    ok, tuned = _run("tune")
    _, default = _run("default")
    assert ok == "True"
    pages = 3 * 22 * 1024 * 1024 // 4096  # one round's buffers
    assert default > 10 * pages  # glibc's default: the rounds fault their buffers in again
    assert tuned < pages  # tuned: the freed buffers are reused


def test_env_turns_tuning_off() -> None:
    ok, _ = _run("tune", KCFED_MALLOC_TUNE="0")
    assert ok == "False"


def test_tune_is_idempotent() -> None:
    from kcfed import malloc

    first = malloc.tune()
    assert malloc.tune() is first
    assert first is GLIBC or os.environ.get("KCFED_MALLOC_TUNE") == "0"
