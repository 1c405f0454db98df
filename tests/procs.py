"""Worker processes for tests: started in their own process group, never left behind, and on
a timeout or a bad exit the failure names the worker and shows its last output lines.

    with Workers() as w:
        a = w.start("process 0", cmd, env=env)
        out = w.finish(a, timeout=900)      # raises AssertionError naming "process 0"

Timeouts are generous on purpose: the test machine may be busy with other tests, and a slow
worker is not a failed one.
"""

from __future__ import annotations

import collections
import dataclasses
import os
import signal
import subprocess
import threading
import time

TAIL_LINES = 40

# LLVM at -O0 and without its expensive passes: a third to a half of a train step's compile
# time, but float results can differ from the optimised code by an ulp, so it is only for
# programs whose numbers are compared with programs compiled the same way: per executable
# (`compile(compiler_options=O0_COMPILER_OPTIONS)`) or for a whole worker process (XLA_FLAGS).
O0_COMPILER_OPTIONS = {
    "xla_backend_optimization_level": 0,
    "xla_llvm_disable_expensive_passes": True,
}
O0_XLA_FLAGS = " ".join(f"--{k}={str(v).lower()}" for k, v in O0_COMPILER_OPTIONS.items())


def o0_env(**extra: str) -> dict:
    """This process's environment with `O0_XLA_FLAGS` appended to XLA_FLAGS (the suite's own
    flags kept), plus `extra` variables."""
    flags = f"{os.environ.get('XLA_FLAGS', '')} {O0_XLA_FLAGS}".strip()
    return dict(os.environ, XLA_FLAGS=flags, **extra)


@dataclasses.dataclass
class Worker:
    name: str
    proc: subprocess.Popen
    lines: collections.deque
    reader: threading.Thread
    log: list

    def output(self) -> str:
        self.reader.join(timeout=5)
        return "".join(self.log)

    def tail(self) -> str:
        return "".join(self.lines) or "(no output)"


def _read(stream, lines: collections.deque, log: list) -> None:
    for line in iter(stream.readline, ""):
        lines.append(line)
        log.append(line)
    stream.close()


def _kill_group(proc: subprocess.Popen) -> None:
    if proc.poll() is not None:
        return
    try:
        os.killpg(proc.pid, signal.SIGKILL)
    except (ProcessLookupError, PermissionError):
        proc.kill()
    proc.wait(timeout=30)


class Workers:
    """A set of worker processes; leaving the `with` block kills every one still running."""

    def __init__(self) -> None:
        self.workers: list[Worker] = []

    def __enter__(self) -> Workers:
        return self

    def __exit__(self, *exc) -> None:
        for w in self.workers:
            _kill_group(w.proc)

    def start(self, name: str, cmd: list[str], env: dict | None = None, cwd=None) -> Worker:
        proc = subprocess.Popen(
            cmd,
            env=env,
            cwd=cwd,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
            start_new_session=True,
        )
        lines: collections.deque = collections.deque(maxlen=TAIL_LINES)
        log: list = []
        reader = threading.Thread(target=_read, args=(proc.stdout, lines, log), daemon=True)
        reader.start()
        worker = Worker(name, proc, lines, reader, log)
        self.workers.append(worker)
        return worker

    def wait(self, worker: Worker, timeout: float) -> int:
        """The worker's exit code; on timeout kill every worker and fail naming this one."""
        deadline = time.monotonic() + timeout
        while worker.proc.poll() is None:
            if time.monotonic() > deadline:
                for w in self.workers:
                    _kill_group(w.proc)
                raise AssertionError(
                    f"worker {worker.name!r} did not finish within {timeout:.0f} s "
                    f"(killed; the machine may be busy). Last output:\n{worker.tail()}"
                )
            time.sleep(0.2)
        worker.reader.join(timeout=5)
        return worker.proc.returncode

    def finish(self, worker: Worker, timeout: float = 900, expect_rc: int | None = 0) -> str:
        """Wait, check the exit code (None: any), and return the worker's whole output."""
        rc = self.wait(worker, timeout)
        if expect_rc is not None and rc != expect_rc:
            raise AssertionError(
                f"worker {worker.name!r} exited with {rc}, wanted {expect_rc}. "
                f"Last output:\n{worker.tail()}"
            )
        return worker.output()


def run(name: str, cmd: list[str], timeout: float = 900, env=None, cwd=None, expect_rc=0) -> str:
    """Run one worker to completion (see `Workers.finish`)."""
    with Workers() as w:
        return w.finish(w.start(name, cmd, env=env, cwd=cwd), timeout, expect_rc)
