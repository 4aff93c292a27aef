"""What the benchmark sections share: timing, memory, the machine, worker processes."""

from __future__ import annotations

import json
import os
import platform
import resource
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import jax

REPO = Path(__file__).resolve().parents[1]


def median(xs) -> float:
    return float(statistics.median(xs))


def seconds(fn, *args) -> float:
    """Wall time of one ``fn(*args)`` call, waiting for its JAX result."""
    t0 = time.perf_counter()
    jax.block_until_ready(fn(*args))
    return time.perf_counter() - t0


def peak_rss_gb() -> float:
    """This process's peak resident set (``VmHWM``) in GB."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) * 1024 / 1e9
    except OSError:
        pass
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024 / 1e9


def load_avg() -> list[float]:
    """The 1, 5 and 15 minute load averages (the machine is shared: absolute speeds move)."""
    return [round(x, 2) for x in os.getloadavg()]


class TreeMemory:
    """Samples the resident memory of this process plus all its descendants (``/proc``) in a
    background thread; ``peak_gb`` is the largest sum seen. (``getrusage(RUSAGE_CHILDREN)`` is
    no use for spawned workers: a child's high-water mark starts at its parent's RSS at fork.)"""

    def __init__(self, interval: float = 0.1):
        self.interval, self.peak_gb, self.workers_peak_gb = interval, 0.0, 0.0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, daemon=True)

    @staticmethod
    def _tree() -> tuple[float, float]:
        me = os.getpid()
        parents, rss = {}, {}
        for entry in os.listdir("/proc"):
            if not entry.isdigit():
                continue
            try:
                with open(f"/proc/{entry}/stat") as f:
                    fields = f.read().rsplit(")", 1)[1].split()
                parents[int(entry)] = int(fields[1])
                rss[int(entry)] = int(fields[21]) * os.sysconf("SC_PAGE_SIZE")
            except (OSError, IndexError, ValueError):
                continue
        tree, frontier = {me}, [me]
        while frontier:
            frontier = [p for p, pp in parents.items() if pp in frontier and p not in tree]
            tree.update(frontier)
        total = sum(rss.get(p, 0) for p in tree)
        return total / 1e9, (total - rss.get(me, 0)) / 1e9

    def _loop(self) -> None:
        while not self._stop.is_set():
            total, workers = self._tree()
            self.peak_gb = max(self.peak_gb, total)
            self.workers_peak_gb = max(self.workers_peak_gb, workers)
            self._stop.wait(self.interval)

    def __enter__(self) -> TreeMemory:
        if Path("/proc/self/stat").exists():
            self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join()


def machine() -> dict:
    """CPU model, cores, memory, library versions, the JAX device and the load at the start."""
    import flax
    import jaxlib

    cpu = platform.processor() or "unknown"
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    memory_gb = None
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemTotal:"):
                memory_gb = round(int(line.split()[1]) * 1024 / 1e9, 1)
    except OSError:
        pass
    try:
        import torch

        torch_version = torch.__version__
    except ImportError:
        torch_version = None
    affinity = getattr(os, "sched_getaffinity", None)
    return {
        "cpu": cpu,
        "cores": os.cpu_count(),
        "usable_cores": len(affinity(0)) if affinity else os.cpu_count(),
        "memory_gb": memory_gb,
        "platform": platform.platform(),
        "python": platform.python_version(),
        "jax": jax.__version__,
        "jaxlib": jaxlib.__version__,
        "flax": flax.__version__,
        "torch": torch_version,
        "backend": jax.default_backend(),
        "device": str(jax.devices()[0]),
        "device_kind": jax.devices()[0].device_kind,
        "device_count": jax.device_count(),
        "xla_flags": os.environ.get("XLA_FLAGS", ""),
        "load_avg_start": load_avg(),
    }


def _worker_command(spec: dict) -> tuple[list[str], dict]:
    """The command line and environment of a ``python -m benchmarks --worker`` process."""
    env = dict(os.environ)
    env["PYTHONPATH"] = str(REPO) + (
        os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else ""
    )
    return [sys.executable, "-m", "benchmarks", "--worker", json.dumps(spec)], env


class Worker:
    """A benchmark configuration in a fresh Python process (``python -m benchmarks --worker``);
    ``result()`` waits for its JSON. Peak-memory figures need a process of their own."""

    def __init__(self, spec: dict, timeout: float = 3600):
        command, env = _worker_command(spec)
        self.spec, self.timeout = spec, timeout
        self.proc = subprocess.Popen(
            command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env
        )

    def result(self) -> dict:
        try:
            stdout, stderr = self.proc.communicate(timeout=self.timeout)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            stdout, stderr = self.proc.communicate()
        lines = [line for line in stdout.splitlines() if line.startswith(RESULT_PREFIX)]
        if self.proc.returncode != 0 or not lines:
            raise RuntimeError(
                f"benchmark worker {self.spec.get('kind')} {self.spec.get('modes', '')} failed "
                f"(exit {self.proc.returncode}):\n{stderr[-3000:]}"
            )
        return json.loads(lines[-1][len(RESULT_PREFIX) :])


RESULT_PREFIX = "BENCH_RESULT "


class Session:
    """A benchmark side in a worker process that stays up between requests: ``ask(command)``
    sends one line and returns the worker's JSON answer (the worker runs :func:`serve`);
    ``ready`` is its first answer, sent once it is set up.

    Sides compared this way keep their own thread pools and allocators and never interleave
    their allocations, and a side that fails ends with its own message.
    """

    def __init__(self, spec: dict):
        command, env = _worker_command(spec)
        self.spec = spec
        self._stderr = tempfile.TemporaryFile(mode="w+")  # a pipe nobody reads could fill up
        self.proc = subprocess.Popen(
            command,
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            stderr=self._stderr,
            text=True,
            env=env,
        )
        self.ready = self._answer()

    def _answer(self) -> dict:
        for line in self.proc.stdout:
            if line.startswith(RESULT_PREFIX):
                return json.loads(line[len(RESULT_PREFIX) :])
        code = self.proc.wait()
        self._stderr.seek(0)
        raise RuntimeError(
            f"benchmark session {self.spec.get('kind')} {self.spec.get('side', '')} ended "
            f"(exit {code}):\n{self._stderr.read()[-3000:]}"
        )

    def ask(self, command: str) -> dict:
        self.proc.stdin.write(command + "\n")
        self.proc.stdin.flush()
        return self._answer()

    def close(self) -> None:
        if self.proc.poll() is None:
            self.proc.stdin.close()
            try:
                self.proc.wait(timeout=60)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        self._stderr.close()

    def __enter__(self) -> Session:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def serve(handlers: dict, ready: dict) -> None:
    """The worker half of :class:`Session`: send ``ready``, then answer each command line read
    from stdin with ``handlers[command]()`` until stdin closes."""
    print(RESULT_PREFIX + json.dumps(ready, default=float), flush=True)
    for line in sys.stdin:
        print(RESULT_PREFIX + json.dumps(handlers[line.strip()](), default=float), flush=True)
