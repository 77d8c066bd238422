"""Stopping a fork fleet is bounded: a child that ignores the forwarded SIGTERM is killed."""

from __future__ import annotations

import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import psutil

SCRIPT = textwrap.dedent("""
    import signal, sys, time
    from kcfed.client import fleet

    fleet.STOP_GRACE_S = 2

    def stuck(folder):
        signal.signal(signal.SIGTERM, signal.SIG_IGN)  # as a child stuck in native code
        print("child up", flush=True)
        while True:
            time.sleep(0.1)

    try:
        fleet.run_fleet([sys.argv[1], sys.argv[2]], ["a", "b"], stuck, slots=0)
    except BaseException as exc:
        print("raised", type(exc).__name__, flush=True)
        sys.exit(3)
""")


def test_a_child_that_ignores_sigterm_is_killed(tmp_path: Path) -> None:
    proc = subprocess.Popen([sys.executable, "-c", SCRIPT, str(tmp_path / "a"),
                             str(tmp_path / "b")], stdout=subprocess.PIPE, text=True)
    children: list[psutil.Process] = []
    try:
        end = time.monotonic() + 60
        while time.monotonic() < end and len(psutil.Process(proc.pid).children()) < 2:
            time.sleep(0.05)
        children = psutil.Process(proc.pid).children()
        assert len(children) == 2
        time.sleep(1)  # the children install their handler
        proc.send_signal(signal.SIGTERM)
        out, _ = proc.communicate(timeout=60)
        assert proc.returncode == 3 and "raised Interrupted" in out, out
        _, alive = psutil.wait_procs(children, timeout=10)
        assert not alive
    finally:
        for c in children:  # ended by their PIDs, whatever happened above
            try:
                c.kill()
            except psutil.NoSuchProcess:
                pass
        if proc.poll() is None:
            proc.kill()
            proc.wait(timeout=10)
