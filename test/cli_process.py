"""A ``dynoslam`` subprocess whose output lines can be awaited (no fixed sleeps)."""

from __future__ import annotations

import contextlib
import json
import subprocess
import sys
import threading
from pathlib import Path
from typing import Any

RUNNING: list[CliProcess] = []  # every process started by a test; conftest ends the survivors after each test


class CliProcess:
    """Runs ``python -m dynoslam_tools.cli ARGS`` (or another ``module``) and collects its merged output line by line.

    A test that fails before it stops its process would leave it running (a recorder spinning for the rest of
    the session was found so): ``end_survivors`` (called by conftest after every test) kills what is left.
    """

    def __init__(
        self, args: list[str], env: dict[str, str], cwd: Path | None = None, module: str = 'dynoslam_tools.cli'
    ) -> None:
        self.process = subprocess.Popen(
            [sys.executable, '-m', module, *args],
            env=env,
            cwd=cwd,
            text=True,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            stdin=subprocess.DEVNULL,
            start_new_session=True,  # its children (a launch's nodes) go with it
        )
        RUNNING.append(self)
        self.lines: list[str] = []
        self._changed = threading.Condition()
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        for line in self.process.stdout:
            with self._changed:
                self.lines.append(line.rstrip('\n'))
                self._changed.notify_all()
        with self._changed:
            self._changed.notify_all()

    def wait_for(self, text: str, timeout_s: float = 30.0) -> bool:
        """Wait until a line containing ``text`` has been printed (False on timeout or exit)."""
        with self._changed:
            return self._changed.wait_for(
                lambda: any(text in line for line in self.lines) or not self._reader.is_alive(), timeout_s
            ) and any(text in line for line in self.lines)

    def finish(self, timeout_s: float = 60.0) -> int:
        """Wait for the exit and the end of its output; return the exit code."""
        code = self.process.wait(timeout=timeout_s)
        self._reader.join(timeout=5.0)
        return code

    def json_result(self) -> dict[str, Any]:
        """The JSON object of the last output line (``--json``)."""
        return json.loads(self.lines[-1])

    def output(self) -> str:
        """Everything printed so far, for assertion messages."""
        return '\n'.join(self.lines)


def end_survivors() -> list[str]:
    """Kill (with their process groups) the processes of the test that are still running; their commands."""
    import os
    import signal

    ended = []
    while RUNNING:
        survivor = RUNNING.pop()
        if survivor.process.poll() is None:
            ended.append(' '.join(survivor.process.args[3:]))
            with contextlib.suppress(ProcessLookupError):
                os.killpg(survivor.process.pid, signal.SIGKILL)
            survivor.process.wait()
    return ended
