"""Run independent jobs (``evaluate``'s episodes) as Ray tasks, on a local Ray instance or an existing cluster.

Optional: it needs the ``ray`` extra (``pip install -e ".[ray]"``); Ray is imported only inside ``run_on_ray``, so
the rest of the product neither needs nor loads it.

- ``address`` None (or ``"local"``) starts a throwaway local Ray instance for the call: every Ray process binds
  to 127.0.0.1 only (Ray's single-node mode, ``RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER=0``, which is what it does on
  macOS and Windows), with no dashboard, no usage statistics, warnings-only logs, a fresh temporary directory
  under the system temp dir (removed afterwards) and a 100 MiB object store. Ray 2.61 enables token
  authentication by default and, the first time, writes its token to ``~/.ray/auth_token``.
- Any other ``address`` is a running cluster's GCS address ``HOST:PORT`` (this machine must be one of its nodes,
  as for any Ray driver) or a Ray Client address ``ray://HOST:PORT`` (needs ``ray[client]``). The address is
  probed first (it must answer as a gRPC server within ``CONNECT_TIMEOUT_S``) and Ray's own connection retries
  are capped, so a cluster that cannot be reached fails within a bounded time with ``core.errors.LinkError``.
- What the call started (the local instance, or the connection) is shut down when it returns, raises or is
  interrupted (Ctrl-C, or SIGTERM, which Ray turns into SystemExit while it runs): unfinished tasks are
  cancelled, and the local instance's processes are waited for.

Threads: each task asks for ``num_cpus=1``, so a cluster runs at most one episode per CPU; for such a task Ray
sets ``OMP_NUM_THREADS=1`` in the worker, and a learned prior limits torch to one thread itself
(``app.setup.load_policy`` -> ``planner.learned.set_threads(1)``), which runs inside the task because
``app.evaluate.run_job`` builds its planner there (``tests/test_ray.py`` checks both in a worker). Ray's own
processes are not light: the GCS, the raylet and every worker process each run 15-25 OS threads.

``fn`` must be importable on the workers (a module-level function such as ``app.evaluate.run_job``), and the
jobs and results picklable. Relative paths inside jobs are resolved in the worker's working directory: the
driver's on a local instance, wherever the node was started on a cluster.
"""

from __future__ import annotations

import contextlib
import importlib
import ipaddress
import os
import shutil
import signal
import socket
import tempfile
import threading
from collections.abc import Callable, Iterator, Sequence
from typing import Any, Final, TypeVar

from core.errors import ConfigError, LinkError, ProjectError, WorkerError

J = TypeVar("J")
R = TypeVar("R")

#: The object store of a local instance (Ray's minimum is 75 MiB); jobs and results are a few hundred bytes.
LOCAL_OBJECT_STORE_BYTES: Final = 100 * 1024 * 1024
#: Seconds to open a TCP connection to a cluster's address before giving up on it.
CONNECT_TIMEOUT_S: Final = 10.0
#: Ray's own budget to reach a cluster's GCS once the address answered: attempts (about a second each) and the
#: timeout of each attempt, in seconds (its defaults, 20 x 30 s, would let a wrong port hang for minutes).
GCS_CONNECT_ATTEMPTS: Final = 5
GCS_ATTEMPT_TIMEOUT_S: Final = 5
#: Every wait for results returns after at most this many seconds (so Ctrl-C is seen), then waits again.
POLL_S: Final = 1.0
#: The longest wait to fetch one finished result (it may have to come from another node).
FETCH_TIMEOUT_S: Final = 60.0
#: Where the local instance's temporary directory is created (under the system temp dir).
TEMP_PREFIX: Final = "ftr-ray-"


class RayTaskFailed(WorkerError):
    """A job's Ray task failed with an error that is not one of the project's (a bug, a crashed worker or a lost
    node); the message names the job and the cause, ``remote_traceback`` has Ray's account of it."""

    def __init__(self, message: str, job: object, remote_traceback: str) -> None:
        super().__init__(message)
        self.job = job
        self.remote_traceback = remote_traceback


def run_on_ray(fn: Callable[[J], R], jobs: Sequence[J], address: str | None,
               progress: Callable[[int, int], None] | None = None, max_in_flight: int | None = None) -> list[R]:
    """``[fn(job) for job in jobs]``, each call a Ray task (``num_cpus=1``), in the jobs' order.

    ``address`` None or "local" starts a local Ray instance on 127.0.0.1 for this call; otherwise it is a running
    cluster's ``HOST:PORT`` (or ``ray://HOST:PORT``). ``progress(done, total)`` is called after each result
    arrives; at most ``max_in_flight`` tasks are submitted and unfinished at a time (None: all at once).

    Raises ConfigError (Ray not installed, a malformed address or ``max_in_flight``, Ray already initialised in
    this process), LinkError (the cluster cannot be reached or joined), the job's own error type with the job
    named when a task raised one of the project's errors (``core.errors.ProjectError``), else RayTaskFailed.
    """
    if max_in_flight is not None and (isinstance(max_in_flight, bool) or not isinstance(max_in_flight, int)
                                      or max_in_flight < 1):
        raise ConfigError(f"max_in_flight must be a whole number >= 1 or None, got {max_in_flight!r}")
    ray = _import_ray()
    jobs = list(jobs)
    local = address is None or address.strip() in ("", "local")
    target = None if local else _parse_address(str(address))
    if ray.is_initialized():
        raise ConfigError("Ray is already initialised in this process; call ray.shutdown() before run_on_ray")
    if not jobs:
        return []
    temp_dir = tempfile.mkdtemp(prefix=TEMP_PREFIX, dir=tempfile.gettempdir()) if local else None
    previous_sigterm = signal.getsignal(signal.SIGTERM) if _in_main_thread() else None
    pending: dict[Any, int] = {}
    try:
        if temp_dir is not None:
            _start_local(ray, temp_dir)
        else:
            assert target is not None
            _connect(ray, str(address).strip(), *target)
        return _run_tasks(ray, fn, jobs, pending, progress, max_in_flight)
    finally:
        if temp_dir is None:  # a cluster: stop this call's unfinished tasks (a local instance just goes)
            for ref in pending:  # only when leaving early: an error, Ctrl-C or SIGTERM
                with contextlib.suppress(Exception):
                    ray.cancel(ref, force=True)
        with contextlib.suppress(Exception):
            ray.shutdown(wait_for_processes=temp_dir is not None)
        if previous_sigterm is not None:  # ray.init installs its own SIGTERM handler in the main thread
            with contextlib.suppress(Exception):
                signal.signal(signal.SIGTERM, previous_sigterm)
        if temp_dir is not None:
            shutil.rmtree(temp_dir, ignore_errors=True)


def _import_ray() -> Any:
    try:
        return importlib.import_module("ray")
    except ImportError:
        raise ConfigError('running episodes on Ray needs Ray: install it with pip install -e ".[ray]"') from None


def _in_main_thread() -> bool:
    return threading.current_thread() is threading.main_thread()


def _parse_address(address: str) -> tuple[str, int, bool]:
    """(host, port, loopback) of "HOST:PORT", "[IPV6]:PORT" or "ray://HOST:PORT"."""
    text = address.strip()
    rest = text.removeprefix("ray://")
    host, sep, port_text = rest.rpartition(":")
    host = host.removeprefix("[").removesuffix("]")
    if not sep or not host or not port_text.isdigit() or not 0 < int(port_text) < 65536 or "/" in rest:
        raise ConfigError(f"Ray address {address!r} is not HOST:PORT or ray://HOST:PORT")
    return host, int(port_text), _is_loopback(host)


def _is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


@contextlib.contextmanager
def _environment(values: dict[str, str], defaults: dict[str, str]) -> Iterator[None]:
    """Set ``values`` (and ``defaults`` where the user has not set them) for ray.init, which hands the environment
    to the processes it starts; restored afterwards."""
    wanted = dict(values)
    wanted.update({k: v for k, v in defaults.items() if k not in os.environ})
    saved = {k: os.environ.get(k) for k in wanted}
    os.environ.update(wanted)
    try:
        yield
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


@contextlib.contextmanager
def _single_node_mode(loopback: bool) -> Iterator[dict[str, str]]:
    """Ray's single-node mode while ray.init runs, when ``loopback``: every process it starts binds to 127.0.0.1
    and this driver uses 127.0.0.1 as its node address (on Linux Ray would otherwise replace 127.0.0.1 by the
    machine's address and listen on all interfaces). Ray reads the switch from the environment at import time,
    so its constant is set too. Yields the environment variables to set."""
    if not loopback:
        yield {}
        return
    constants: Any = importlib.import_module("ray._private.ray_constants")
    saved = getattr(constants, "ENABLE_RAY_CLUSTER", None)
    constants.ENABLE_RAY_CLUSTER = False
    try:
        yield {"RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER": "0"}
    finally:
        if saved is not None:
            constants.ENABLE_RAY_CLUSTER = saved


#: Environment for every ray.init here, unless the user set it: no usage statistics.
_QUIET_DEFAULTS: Final = {"RAY_USAGE_STATS_ENABLED": "0"}


def _start_local(ray: Any, temp_dir: str) -> None:
    import logging

    with _single_node_mode(True) as env, _environment(env, _QUIET_DEFAULTS):
        ray.init(address="local", include_dashboard=False, object_store_memory=LOCAL_OBJECT_STORE_BYTES,
                 logging_level=logging.WARNING, log_to_driver=False, _temp_dir=temp_dir,
                 _node_ip_address="127.0.0.1")
    node_ip = ray.util.get_node_ip_address()
    if not _is_loopback(node_ip):
        raise ConfigError(f"the local Ray instance uses {node_ip} instead of 127.0.0.1 (Ray {ray.__version__}); "
                          'install the tested range with pip install -e ".[ray]"')


def _connect(ray: Any, address: str, host: str, port: int, loopback: bool) -> None:
    import logging

    _probe(address, host, port)
    capped = {"RAY_gcs_server_port_wait_time_s": str(GCS_CONNECT_ATTEMPTS),
              "RAY_py_gcs_connect_timeout_s": str(GCS_ATTEMPT_TIMEOUT_S),
              "RAY_gcs_rpc_server_connect_timeout_s": str(GCS_ATTEMPT_TIMEOUT_S)}
    try:
        with _single_node_mode(loopback) as env, _environment(env, {**_QUIET_DEFAULTS, **capped}):
            ray.init(address=address, logging_level=logging.WARNING, log_to_driver=False)
    except Exception as exc:
        first = (str(exc).strip().splitlines() or [type(exc).__name__])[0].rstrip(".")
        raise LinkError(f"cannot join the Ray cluster at {address} ({first})") from exc


#: What a gRPC (HTTP/2) client sends first: the connection preface and an empty SETTINGS frame. A Ray GCS (or Ray
#: Client server) answers with its own SETTINGS frame at once; a port that is silent, closed or not HTTP/2 fails.
_HTTP2_PREFACE: Final = b"PRI * HTTP/2.0\r\n\r\nSM\r\n\r\n" + bytes([0, 0, 0, 4, 0, 0, 0, 0, 0])
_HTTP2_SETTINGS: Final = 4


def _probe(address: str, host: str, port: int) -> None:
    """LinkError unless (host, port) answers as a gRPC server within CONNECT_TIMEOUT_S, name lookup included (the
    probe runs in a daemon thread that is given up on after that). With TLS (RAY_USE_TLS) only TCP is checked."""
    tls = os.environ.get("RAY_USE_TLS", "").strip().lower() in ("1", "true", "yes")
    outcome: list[str | None] = []

    def attempt() -> None:
        try:
            with socket.create_connection((host, port), timeout=CONNECT_TIMEOUT_S) as sock:
                if not tls:
                    sock.sendall(_HTTP2_PREFACE)
                    head = sock.recv(9)
                    if len(head) < 4 or head[3] != _HTTP2_SETTINGS:
                        outcome.append("it does not answer as a Ray cluster")
                        return
            outcome.append(None)
        except TimeoutError:
            outcome.append(f"no answer within {CONNECT_TIMEOUT_S:g} s")
        except OSError as exc:
            outcome.append((exc.strerror or str(exc) or type(exc).__name__).lower())

    thread = threading.Thread(target=attempt, name="ray-address-probe", daemon=True)
    thread.start()
    thread.join(CONNECT_TIMEOUT_S + 1.0)
    if outcome and outcome[0] is None:
        return
    why = outcome[0] if outcome else f"no answer within {CONNECT_TIMEOUT_S:g} s"
    raise LinkError(f"cannot reach the Ray cluster at {address} ({why})")


def _run_tasks(ray: Any, fn: Callable[[J], R], jobs: list[J], pending: dict[Any, int],
               progress: Callable[[int, int], None] | None, max_in_flight: int | None) -> list[R]:
    """Submit the jobs (at most ``max_in_flight`` unfinished), collect the results by index as they arrive;
    ``pending`` (ref -> index) is left holding the unfinished tasks when this raises."""
    task = ray.remote(num_cpus=1)(_call)
    fn_ref = ray.put(fn)  # shipped once; Ray hands every task the function itself
    total = len(jobs)
    limit = total if max_in_flight is None else max_in_flight
    results: list[Any] = [None] * total
    submitted = done = 0
    while done < total:
        while submitted < total and len(pending) < limit:
            pending[task.remote(fn_ref, jobs[submitted])] = submitted
            submitted += 1
        ready, _ = ray.wait(list(pending), num_returns=1, timeout=POLL_S)
        for ref in ready:
            index = pending[ref]
            try:
                results[index] = ray.get(ref, timeout=FETCH_TIMEOUT_S)
            except ray.exceptions.RayError as err:
                raise _task_error(ray, err, jobs[index], index, total) from err
            del pending[ref]
            done += 1
            if progress is not None:
                progress(done, total)
    return results


def _call(fn: Callable[[J], R], job: J) -> R:
    """The Ray task: one job (a trampoline, so that ``fn`` may be any picklable callable, a builtin included)."""
    return fn(job)


def _task_error(ray: Any, err: Exception, job: object, index: int, total: int) -> Exception:
    """The error to raise for job ``index`` whose task failed with ``err``: the job's own error type, the job
    named, for one of the project's errors; RayTaskFailed otherwise."""
    cause = err.cause if isinstance(err, ray.exceptions.RayTaskError) else None
    where = f"job {index + 1} of {total} ({job!r})"
    if isinstance(cause, ProjectError):
        try:
            return type(cause)(f"{where} failed on Ray: {cause}")
        except Exception:  # an error type that does not take one message
            pass
    what = f"{type(cause).__name__}: {cause}" if cause is not None else type(err).__name__
    return RayTaskFailed(f"{where} failed on Ray: {what}", job, str(err))
