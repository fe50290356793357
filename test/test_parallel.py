"""The episode pool: results in order, and one Ctrl-C stops the parent and its busy workers at once."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

from dynoslam_common.parallel import imap_episodes

BUSY_POOL = '''
import signal, sys, time
from pathlib import Path
from dynoslam_common.parallel import imap_episodes
signal.signal(signal.SIGINT, signal.default_int_handler)  # as in a terminal, whatever this test's process ignores

def work(seed):
    Path(sys.argv[1], f'started_{seed}').touch()
    time.sleep(60)
    return seed

if __name__ == '__main__':
    try:
        list(imap_episodes(work, range(4), 2))
    except KeyboardInterrupt:
        print('interrupted', flush=True)
        sys.exit(130)
'''


def _square(seed: int) -> int:
    return seed * seed


def test_results_come_in_seed_order() -> None:
    assert list(imap_episodes(_square, [3, 1, 2], 1)) == [9, 1, 4]
    assert list(imap_episodes(abs, [-3, 1, -2], 2)) == [3, 1, 2]


def test_one_interrupt_stops_the_pool(tmp_path: Path) -> None:
    script = tmp_path / 'busy.py'
    script.write_text(BUSY_POOL)
    process = subprocess.Popen([sys.executable, str(script), str(tmp_path)], stdout=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 60.0
    while len(list(tmp_path.glob('started_*'))) < 2:  # both workers busy in a task
        assert process.poll() is None and time.monotonic() < deadline
        time.sleep(0.05)
    os.kill(process.pid, signal.SIGINT)
    assert process.wait(timeout=10.0) == 130
    assert process.stdout.read().strip() == 'interrupted'
