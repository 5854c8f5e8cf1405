"""tests/conftest.py's reaper: a killed test run's processes are ended at the next session start,
those of a running session are not."""

from __future__ import annotations

import os
import subprocess
import sys

from conftest import SESSION_ENV, reap_orphans


def _sleeper(tag: str) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"],
                            env={**os.environ, SESSION_ENV: tag})


def test_reaps_the_processes_of_a_dead_session_only() -> None:
    gone = subprocess.Popen(["true"])
    gone.wait()  # its pid now names no process: a session that was killed
    orphan, ours = _sleeper(str(gone.pid)), _sleeper(str(os.getpid()))
    try:
        assert orphan.pid in reap_orphans()
        assert orphan.wait(5) is not None
        assert ours.poll() is None
    finally:
        for p in (orphan, ours):
            p.kill()
            p.wait()
