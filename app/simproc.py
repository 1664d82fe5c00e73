"""Start ``python -m sim`` as a separate process on a free loopback port, and stop it by process id."""

from __future__ import annotations

import logging
import os
import queue
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Sequence

from core.errors import LinkError

log = logging.getLogger(__name__)

#: JSBSim loads and trims its aircraft before it serves: allow for it.
START_TIMEOUT_S = 60.0
STOP_TIMEOUT_S = 5.0


class SimulatorProcess:
    """``python -m sim --model MODEL --listen tcp:127.0.0.1:0 ...`` as a child process; ``url`` is the bound
    address it reports. ``wind`` is passed as ``--wind`` (calm, random or SPEED_KT@DIR_DEG[Ggust]; None leaves
    the simulator's default, calm); the simulator draws it from ``seed``. A context manager: leaving it stops the
    process (SIGTERM, then SIGKILL); a process of ours that dies without stopping it (SIGKILL) takes it along
    (``--parent``: the simulator stops within a second of being orphaned)."""

    def __init__(self, model: str, start: str, speedup: float = 1.0, seed: int | None = None,
                 extra_args: Sequence[str] = (), start_timeout_s: float = START_TIMEOUT_S,
                 wind: str | None = None) -> None:
        self.model = model
        cmd = [sys.executable, "-m", "sim", "--model", model, "--listen", "tcp:127.0.0.1:0", "--start", start,
               "--speedup", repr(float(speedup)), "--parent", str(os.getpid())]
        if seed is not None:
            cmd += ["--seed", str(seed)]
        if wind is not None:
            cmd += ["--wind", str(wind)]
        cmd += list(extra_args)
        self.cmd = cmd
        self.start_timeout_s = start_timeout_s
        self.proc: subprocess.Popen[str] | None = None
        self.url = ""
        self._stderr: list[str] = []

    @property
    def pid(self) -> int:
        return -1 if self.proc is None else self.proc.pid

    @property
    def stderr_tail(self) -> list[str]:
        """The last 50 lines the simulator wrote on stderr (its warnings, e.g. that it cannot keep up)."""
        return list(self._stderr)

    def start(self) -> str:
        """Start the process and wait for its ``listening URL`` line; returns the URL."""
        self.proc = subprocess.Popen(self.cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                                     stdin=subprocess.DEVNULL, env={**os.environ, "PYTHONUNBUFFERED": "1"})
        lines: queue.Queue[str | None] = queue.Queue()

        proc = self.proc

        # Each pump closes its pipe at the end of the stream (the process exited), so that a stopped simulator
        # leaves no descriptor open however long this object lives.
        def pump_stdout() -> None:
            assert proc.stdout is not None
            with proc.stdout:
                for line in proc.stdout:
                    lines.put(line)
            lines.put(None)

        def pump_stderr() -> None:
            assert proc.stderr is not None
            with proc.stderr:
                for line in proc.stderr:
                    self._stderr.append(line.rstrip())
                    del self._stderr[:-50]

        threading.Thread(target=pump_stdout, daemon=True, name="sim-stdout").start()
        threading.Thread(target=pump_stderr, daemon=True, name="sim-stderr").start()
        deadline = time.monotonic() + self.start_timeout_s
        while True:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                self.stop()
                raise LinkError(f"the {self.model} simulator did not start serving within "
                                f"{self.start_timeout_s:.0f} s")
            try:
                line = lines.get(timeout=min(remaining, 0.5))
            except queue.Empty:
                continue
            if line is None:
                self.stop()
                why = self._stderr[-1] if self._stderr else f"exit status {self.proc.returncode}"
                raise LinkError(f"the {self.model} simulator exited before serving: {why}")
            if line.startswith("listening "):
                self.url = line.split(None, 1)[1].strip()
                log.info("simulator pid %d serving %s", self.proc.pid, self.url)
                return self.url

    def stop(self) -> None:
        """SIGTERM, wait, then SIGKILL: never leaves the process behind, never waits forever."""
        if self.proc is None or self.proc.poll() is not None:
            return
        try:
            self.proc.send_signal(signal.SIGTERM)
            self.proc.wait(timeout=STOP_TIMEOUT_S)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait(timeout=STOP_TIMEOUT_S)
        except ProcessLookupError:
            pass

    def __enter__(self) -> SimulatorProcess:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()
