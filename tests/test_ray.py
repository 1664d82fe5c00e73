"""app.ray_runner: evaluation episodes as Ray tasks give the in-process outcomes, in the jobs' order, on a local
instance started for the call and on a running cluster (``ray start --head``), both on 127.0.0.1 only; failures
name the job; an unreachable address is a LinkError in bounded time; without Ray, a ConfigError.

The cluster tests are slow (a Ray instance takes a few seconds to start); they are skipped only when Ray cannot
be imported (``pip install -e ".[ray]"``).
"""

from __future__ import annotations

import dataclasses
import importlib.util
import json
import math
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any, NamedTuple

import pytest

from app import ray_runner
from app.evaluate import EpisodeJob, run_job
from app.ray_runner import RayTaskFailed, run_on_ray
from core.errors import ConfigError, LinkError

needs_ray = pytest.mark.skipif(importlib.util.find_spec("ray") is None,
                               reason='Ray is not installed (pip install -e ".[ray]")')

#: Every wait on the test cluster (its start, its stop) ends after this many seconds.
CLUSTER_TIMEOUT_S = 60.0


def episode_jobs(scenarios: tuple[str, ...] = ("W->R26", "R26->N"), seeds: tuple[int, ...] = (0, 1),
                 stl_modes: tuple[bool, ...] = (False, True), policy: str = "heuristic") -> list[EpisodeJob]:
    """The only place that builds EpisodeJob: short episodes (20 simulations, 3 decisions), one per scenario, STL
    mode and seed."""
    return [EpisodeJob(scenario=scenario, policy=policy, stl=stl, seed=seed, simulations=20, max_steps=3)
            for scenario in scenarios for stl in stl_modes for seed in seeds]


# --- processes and sockets, from /proc -----------------------------------------------------------------------------


def same_outcomes(got: list[Any], expected: list[Any]) -> bool:
    """Element by element the same type and the same fields, floats to the last bit (their repr), NaN equal to
    NaN (a NaN that went through pickle is another object, so == between the dataclasses would say no)."""
    def canonical(outcome: Any) -> str:
        return type(outcome).__qualname__ + json.dumps(dataclasses.asdict(outcome), sort_keys=True, default=repr)

    return [canonical(o) for o in got] == [canonical(o) for o in expected]


def descendants(root: int) -> set[int]:
    """Process ids of every live descendant of ``root``."""
    children: dict[int, list[int]] = {}
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            stat = (entry / "stat").read_text()
        except OSError:
            continue
        fields = stat[stat.rindex(")") + 2:].split()
        if fields[0] != "Z":  # a zombie is gone, only not yet reaped
            children.setdefault(int(fields[1]), []).append(int(entry.name))
    out: set[int] = set()
    todo = [root]
    while todo:
        for child in children.get(todo.pop(), []):
            if child not in out:
                out.add(child)
                todo.append(child)
    return out


def wait_gone(pids: set[int], timeout: float = CLUSTER_TIMEOUT_S) -> set[int]:
    """The pids still alive after up to ``timeout`` seconds."""
    deadline = time.monotonic() + timeout
    alive = set(pids)
    while alive and time.monotonic() < deadline:
        alive = {p for p in alive if Path(f"/proc/{p}").exists() and not _zombie(p)}
        if alive:
            time.sleep(0.2)
    return alive


def _zombie(pid: int) -> bool:
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return True
    return stat[stat.rindex(")") + 2:].split()[0] == "Z"


def listening_addresses(pids: set[int]) -> set[str]:
    """The local IP addresses of the TCP sockets in LISTEN state that the processes ``pids`` hold."""
    inodes: set[str] = set()
    for pid in pids:
        try:
            fds = list(Path(f"/proc/{pid}/fd").iterdir())
        except OSError:
            continue
        for fd in fds:
            try:
                target = os.readlink(fd)
            except OSError:
                continue
            if target.startswith("socket:["):
                inodes.add(target[len("socket:["):-1])
    out: set[str] = set()
    for table, width in (("/proc/net/tcp", 4), ("/proc/net/tcp6", 16)):
        try:
            lines = Path(table).read_text().splitlines()[1:]
        except OSError:
            continue
        for line in lines:
            cols = line.split()
            if cols[3] == "0A" and cols[9] in inodes:  # 0A: LISTEN
                raw = bytes.fromhex(cols[1].split(":")[0])
                # /proc prints the address as 32-bit words in host (little-endian) order
                words = b"".join(raw[i:i + 4][::-1] for i in range(0, width, 4))
                out.add(socket.inet_ntop(socket.AF_INET if width == 4 else socket.AF_INET6, words))
    return out


def is_loopback(ip: str) -> bool:
    return ip.startswith("127.") or ip in ("::1", "::ffff:127.0.0.1") or ip.startswith("::ffff:127.")


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def ray_temp_dirs() -> set[str]:
    return {p.name for p in Path(tempfile.gettempdir()).glob(ray_runner.TEMP_PREFIX + "*")}


# --- without Ray, bad arguments, unreachable clusters -------------------------------------------------------------


def test_without_ray_is_a_config_error(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "ray", None)  # import ray now raises ImportError
    with pytest.raises(ConfigError, match=r'pip install -e "\.\[ray\]"') as info:
        run_on_ray(run_job, episode_jobs(), None)
    assert "\n" not in str(info.value)


@needs_ray
@pytest.mark.parametrize("address", ["nowhere", "127.0.0.1", "127.0.0.1:http", "127.0.0.1:0", "ray://:6379"])
def test_malformed_address_is_a_config_error(address: str) -> None:
    with pytest.raises(ConfigError, match="HOST:PORT"):
        run_on_ray(run_job, episode_jobs(), address)


@needs_ray
def test_bad_max_in_flight_is_a_config_error() -> None:
    with pytest.raises(ConfigError, match="max_in_flight"):
        run_on_ray(run_job, episode_jobs(), None, max_in_flight=0)


@needs_ray
def test_ray_already_initialised_is_a_config_error(monkeypatch: pytest.MonkeyPatch) -> None:
    import ray

    monkeypatch.setattr(ray, "is_initialized", lambda: True)
    with pytest.raises(ConfigError, match="already initialised"):
        run_on_ray(run_job, episode_jobs(), None)


@needs_ray
def test_unreachable_address_is_a_link_error_within_bounded_time(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(ray_runner, "CONNECT_TIMEOUT_S", 1.0)
    closed = socket.socket()
    closed.bind(("127.0.0.1", 0))  # bound, not listening: the connection is refused
    silent = socket.socket()
    silent.bind(("127.0.0.1", 0))
    silent.listen(4)  # accepts and never answers, as a wrong port might
    try:
        for sock, why in ((closed, "refused"), (silent, "no answer")):
            address = f"127.0.0.1:{sock.getsockname()[1]}"
            start = time.monotonic()
            with pytest.raises(LinkError, match="cannot reach the Ray cluster") as info:
                run_on_ray(run_job, episode_jobs(), address)
            assert time.monotonic() - start < 5.0
            assert address in str(info.value) and why in str(info.value) and "\n" not in str(info.value)
    finally:
        closed.close()
        silent.close()


# --- a local instance started by run_on_ray ------------------------------------------------------------------------


@needs_ray
@pytest.mark.slow
def test_local_instance_gives_the_in_process_outcomes_in_order() -> None:
    jobs = episode_jobs()
    expected = [run_job(job) for job in jobs]
    temp_before = ray_temp_dirs()
    processes_before = descendants(os.getpid())
    progress: list[tuple[int, int]] = []
    seen_listening: set[str] = set()
    seen_processes: set[int] = set()

    def on_progress(done: int, total: int) -> None:
        progress.append((done, total))
        if done == 1:  # the instance is up: what does it listen on?
            seen_processes.update(descendants(os.getpid()) - processes_before)
            seen_listening.update(listening_addresses(seen_processes | {os.getpid()}))

    got = run_on_ray(run_job, jobs, None, progress=on_progress, max_in_flight=3)

    assert same_outcomes(got, expected)
    assert progress == [(k, len(jobs)) for k in range(1, len(jobs) + 1)]
    assert seen_processes, "no Ray process was seen while the tasks ran"
    assert seen_listening, "no listening socket was seen while the tasks ran"
    assert all(is_loopback(ip) for ip in seen_listening), f"Ray listened beyond loopback: {sorted(seen_listening)}"
    assert not wait_gone(seen_processes), "Ray processes were left behind"
    assert not descendants(os.getpid()) - processes_before
    assert ray_temp_dirs() == temp_before, "the Ray temporary directory was left behind"


@needs_ray
@pytest.mark.slow
def test_local_instance_failures_name_the_job_and_leave_nothing() -> None:
    jobs = episode_jobs(scenarios=("W->R26",), seeds=(0,), stl_modes=(True,))
    jobs += episode_jobs(scenarios=("W->R26",), seeds=(1,), stl_modes=(True,), policy="no-such-policy")
    processes_before = descendants(os.getpid())
    with pytest.raises(ConfigError, match=r"job 2 of 2 \(EpisodeJob\(.*no-such-policy.*\) failed on Ray: "
                                          r"unknown policy 'no-such-policy'"):
        run_on_ray(run_job, jobs, None)
    assert not wait_gone(descendants(os.getpid()) - processes_before), "Ray processes were left behind"


# --- a running cluster (ray start --head on 127.0.0.1) --------------------------------------------------------------


class Cluster(NamedTuple):
    address: str  #: HOST:PORT of its GCS
    pid: int  #: of ``ray start``


@pytest.fixture(scope="module")
def ray_cluster() -> Iterator[Cluster]:
    """A one-node Ray cluster on 127.0.0.1 for this module (``ray start --head --block``, stopped by its process
    id with SIGTERM, which stops every process it started)."""
    port = free_port()
    temp_dir = tempfile.mkdtemp(prefix=ray_runner.TEMP_PREFIX + "cluster-")
    log = Path(temp_dir) / "ray_start.log"
    env = dict(os.environ, RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER="0",  # loopback only (Ray's single-node mode)
               RAY_USAGE_STATS_ENABLED="0", RAY_GRACEFUL_SHUTDOWN_DRAIN_TIMEOUT_S="0")
    cmd = [sys.executable, "-m", "ray.scripts.scripts", "start", "--head", "--block",
           "--node-ip-address", "127.0.0.1", "--port", str(port), "--num-cpus", "2", "--include-dashboard", "false",
           "--disable-usage-stats", "--temp-dir", temp_dir,
           "--object-store-memory", str(ray_runner.LOCAL_OBJECT_STORE_BYTES)]
    with open(log, "wb") as out:
        proc = subprocess.Popen(cmd, stdout=out, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, env=env,
                                cwd=Path(__file__).resolve().parent.parent)
    started: set[int] = set()
    try:
        deadline = time.monotonic() + CLUSTER_TIMEOUT_S
        while b"Ray runtime started" not in log.read_bytes():
            assert proc.poll() is None, f"ray start exited: {log.read_text(errors='replace')[-2000:]}"
            assert time.monotonic() < deadline, f"ray start did not start: {log.read_text(errors='replace')[-2000:]}"
            time.sleep(0.2)
        started = descendants(proc.pid)
        listening = listening_addresses(started)
        assert listening and all(map(is_loopback, listening)), f"the cluster listens on {sorted(listening)}"
        yield Cluster(f"127.0.0.1:{port}", proc.pid)
    finally:
        started |= descendants(proc.pid) | {proc.pid}
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(CLUSTER_TIMEOUT_S)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(CLUSTER_TIMEOUT_S)
        left = wait_gone(started, 20.0)
        for pid in left:  # only processes of this cluster, by id
            os.kill(pid, signal.SIGKILL)
        shutil.rmtree(temp_dir, ignore_errors=True)
        assert not left, f"ray start left processes behind: {sorted(left)}"


@needs_ray
@pytest.mark.slow
def test_cluster_address_gives_the_in_process_outcomes_in_order(ray_cluster: Cluster) -> None:
    jobs = episode_jobs()
    expected = [run_job(job) for job in jobs]
    progress: list[tuple[int, int]] = []
    got = run_on_ray(run_job, jobs, ray_cluster.address,
                     progress=lambda done, total: progress.append((done, total)), max_in_flight=2)
    assert same_outcomes(got, expected)
    assert progress == [(k, len(jobs)) for k in range(1, len(jobs) + 1)]
    cluster = descendants(ray_cluster.pid) | {ray_cluster.pid}
    assert not descendants(os.getpid()) - cluster, "the driver left processes of its own"


@needs_ray
@pytest.mark.slow
def test_cluster_task_errors_name_the_job(ray_cluster: Cluster) -> None:
    with pytest.raises(RayTaskFailed, match=r"job 2 of 3 \(-1\.0\) failed on Ray: ValueError: math domain error"
                       ) as info:
        run_on_ray(math.sqrt, [4.0, -1.0, 9.0], ray_cluster.address)
    assert info.value.job == -1.0 and "ValueError" in info.value.remote_traceback
    assert run_on_ray(math.sqrt, [4.0, 9.0], ray_cluster.address) == [2.0, 3.0]  # the cluster is still usable


@needs_ray
@pytest.mark.slow
def test_learned_policy_uses_one_torch_thread_in_a_ray_worker(ray_cluster: Cluster) -> None:
    jobs = episode_jobs(scenarios=("W->R26",), seeds=(0,), stl_modes=(True,), policy="bc")

    def run_and_count_threads(job: EpisodeJob) -> tuple[Any, int, str | None, int]:
        import torch  # the worker's torch, after run_job set up the learned prior in this task

        outcome = run_job(job)
        return outcome, torch.get_num_threads(), os.environ.get("OMP_NUM_THREADS"), os.cpu_count() or 0

    [(outcome, threads, omp, cpus)] = run_on_ray(run_and_count_threads, jobs, ray_cluster.address)
    assert same_outcomes([outcome], [run_job(jobs[0])])
    assert threads == 1, f"torch ran {threads} threads in a Ray worker (OMP_NUM_THREADS={omp}, {cpus} CPUs)"
