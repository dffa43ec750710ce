"""A driver killed mid-stage takes the local pool's workers with it: none runs on, burning a core."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

TASK = """
import os, time
from pathlib import Path

def long_task(shared, item):
    Path(shared.get()).joinpath(f"worker-{os.getpid()}").touch()
    time.sleep(120)
    return item
"""

DRIVER = """
import os, signal, sys, time
from pathlib import Path
sys.path.insert(0, {folder!r})
from slow_tasks import long_task
from geoalign.parallel import ExecutorConfig, open_executor

folder = Path({folder!r})
ex = open_executor(ExecutorConfig(workers=2))
results = ex.imap(long_task, ex.share(str(folder)), [0, 1])
import threading
threading.Thread(target=lambda: list(results), daemon=True).start()
while len(list(folder.glob("worker-*"))) < 2:
    time.sleep(0.1)
os.kill(os.getpid(), signal.SIGKILL)
"""


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    try:  # a zombie (dead, not yet reaped by init) counts as gone
        return Path(f"/proc/{pid}/stat").read_text().split()[2] != "Z"
    except FileNotFoundError:
        return False


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="parent-death signal is Linux's")
def test_workers_die_with_a_killed_driver(tmp_path: Path) -> None:
    (tmp_path / "slow_tasks.py").write_text(textwrap.dedent(TASK))
    driver = subprocess.run(
        [sys.executable, "-c", DRIVER.format(folder=str(tmp_path))], timeout=120, capture_output=True, text=True
    )
    assert driver.returncode == -9, driver.stderr  # it did kill itself mid-stage
    pids = [int(p.name.split("-")[1]) for p in tmp_path.glob("worker-*")]
    assert len(pids) == 2
    deadline = time.monotonic() + 20.0
    while any(_alive(p) for p in pids) and time.monotonic() < deadline:
        time.sleep(0.2)
    assert not any(_alive(p) for p in pids), "a worker outlived its killed driver"


HOLDER = """
import sys, time
from geoalign.parallel.local import ProcessPoolTaskExecutor
ex = ProcessPoolTaskExecutor(1)
shared = ex.share(b"x" * 1000)
print(shared.path, flush=True)
time.sleep(600)
"""


def test_a_killed_drivers_shared_inputs_are_swept_by_the_next_pool(tmp_path: Path, monkeypatch) -> None:
    """kill -9 leaves a driver's shared-input folder in the temporary directory; the next pool
    that shares something removes it, and leaves a live driver's alone."""
    import signal
    import tempfile

    from geoalign.parallel.local import SHARED_PREFIX, ProcessPoolTaskExecutor

    tmp = tmp_path / "tmp"
    tmp.mkdir()
    monkeypatch.setattr(tempfile, "tempdir", str(tmp))
    env = {**os.environ, "TMPDIR": str(tmp)}
    drivers = [
        subprocess.Popen([sys.executable, "-c", HOLDER], stdout=subprocess.PIPE, text=True, env=env) for _ in "ab"
    ]
    try:
        dead, live = (Path(d.stdout.readline().strip()).parent for d in drivers)  # type: ignore[union-attr]
        assert dead.parent == live.parent == tmp and dead.name.startswith(SHARED_PREFIX)
        os.kill(drivers[0].pid, signal.SIGKILL)
        drivers[0].wait()
        old = time.time() - 60
        for folder in (dead, live):
            os.utime(folder, (old, old))  # past the age a just-made folder is spared for
        ex = ProcessPoolTaskExecutor(1)
        try:
            mine = Path(ex.share(1).path).parent
            assert not dead.exists(), "the killed driver's folder was not swept"
            assert live.is_dir() and any(live.iterdir()), "a live driver's folder was swept"
        finally:
            ex.close()
        assert not mine.exists()
    finally:
        drivers[1].kill()
        drivers[1].wait()
