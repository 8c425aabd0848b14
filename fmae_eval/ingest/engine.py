"""Where a source's reading runs: `local` (this machine's reader processes, each source's own) or
`ray` (tasks on a Ray cluster, `--engine ray`). Ray is an optional extra (`pip install fmae[ray]`):
only this module imports it, and only when the ray engine is asked for.

Whatever the engine, the tasks only read, validate and build rows (`TableBatch`es, Arrow tables);
they come back to the driver in order, and the driver writes them through the one writing loop
(loop.py), so the database, `ingest_errors`, re-ingest and the summary are the same as a local run.
"""

from __future__ import annotations

import contextlib
import os
import signal
import socket
from collections import deque
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TypeVar

from fmae_eval.errors import FmaeError
from fmae_eval.stopping import Stopped, signals_deferred

ENGINES = ("local", "ray")
RAY_PIN = "ray==2.40.0"
TASK_RETRIES = 3  # a task (or an actor's call) whose worker process dies is run again up to this many times
IN_FLIGHT_PER_ACTOR = 2  # items sent ahead per actor: the next one is there when an actor finishes
IN_FLIGHT_PER_CPU = 4  # tasks submitted ahead per cluster CPU: reading goes on while the driver writes
# how long `--ray-address` may take to accept a TCP connection before the run is refused: a closed port
# refuses at once, a host that does not answer (firewalled, down) takes this long; a head node that
# answers at all does so within milliseconds, even across a continent (Ray's own first GCS connect
# allows 5 s per try, and retries for minutes)
CONNECT_TIMEOUT_S = 5.0

T = TypeVar("T")
R = TypeVar("R")


@dataclass(frozen=True)
class Engine:
    """`name`: "local" or "ray"; `address`: the Ray cluster to join (`ray start --head` prints it; None:
    start a local Ray on this machine, unless this process already joined one); `cpus`: the CPUs of that
    local Ray (0: one per core)."""

    name: str = "local"
    address: str | None = None
    cpus: int = 0

    @property
    def is_ray(self) -> bool:
        """Whether the reading runs as Ray tasks."""
        return self.name == "ray"

    def check(self) -> None:
        """Raises FmaeError for an unknown engine, options the engine does not take, or `ray` without
        the ray extra installed (before any database is opened)."""
        if self.name not in ENGINES:
            raise FmaeError(f"--engine {self.name!r} is not one of: {', '.join(ENGINES)}")
        if not self.is_ray:
            if self.address is not None or self.cpus:
                raise FmaeError("--ray-address and --ray-cpus go with --engine ray")
            return
        if self.cpus < 0:
            raise FmaeError(f"--ray-cpus {self.cpus}: give a positive number (0: one per core)")
        if self.address is not None and self.cpus:
            raise FmaeError("--ray-cpus sizes a local Ray; a cluster given by --ray-address has its own CPUs")
        _ray()

    def joined(self) -> contextlib.AbstractContextManager[Any]:
        """For the length of a run: with `ray`, this process joined to the cluster at `address` (refused
        in one line, within CONNECT_TIMEOUT_S, when nothing answers there) or to a local Ray started
        here; nothing with `local`. Entered before the database is opened, so that a cluster that
        cannot be reached leaves no database file behind."""
        return _joined(self) if self.is_ray else contextlib.nullcontext()


def _host_port(address: str) -> tuple[str, int] | None:
    """(host, port) of a `--ray-address` such as HOST:6379, [::1]:6379 or ray://HOST:10001; None for
    `auto` and any form Ray resolves itself."""
    rest = address.split("://", 1)[1] if "://" in address else address
    host, sep, port = rest.rpartition(":")
    if not sep or not port.isdigit() or not host:
        return None
    return host.strip("[]"), int(port)


def _reachable(address: str, timeout_s: float = CONNECT_TIMEOUT_S) -> None:
    """Raises FmaeError, in one line naming `address`, unless something accepts a TCP connection there
    within `timeout_s` (Ray itself would retry for minutes)."""
    where = _host_port(address)
    if where is None:
        return
    try:
        with socket.create_connection(where, timeout=timeout_s):
            pass
    except OSError as exc:
        reason = "no answer within {:g} s".format(timeout_s) if isinstance(exc, TimeoutError) else (
            exc.strerror or type(exc).__name__)
        raise FmaeError(f"--ray-address {address}: no Ray cluster there ({reason}); start one with "
                        "`ray start --head` and pass the address it prints (`ray status` on the head shows it), "
                        "or leave out --ray-address for a local Ray") from None


def _ray() -> Any:
    """The ray module, or FmaeError saying how to install it."""
    try:
        import ray  # lazy: ray is an optional extra
    except ImportError as exc:
        raise FmaeError(f"--engine ray needs the ray extra: pip install 'fmae[ray]' (or {RAY_PIN}); "
                        f"importing ray failed: {exc}") from None
    return ray


@contextlib.contextmanager
def _joined(engine: Engine) -> Iterator[Any]:
    """The ray module, connected: to `engine.address`, to the Ray this process already joined, or to a
    local Ray started here (and shut down afterwards)."""
    ray = _ray()
    if ray.is_initialized():
        yield ray
        return
    if engine.address is not None:
        _reachable(engine.address)
    package_root = str(Path(__file__).resolve().parents[2])
    path = os.pathsep.join(p for p in (package_root, os.environ.get("PYTHONPATH", "")) if p)
    options: dict[str, Any] = {"include_dashboard": False, "log_to_driver": False, "configure_logging": False}
    started = False
    try:
        # Ray's init replaces the SIGTERM handler with its own (sys.exit): the handlers in place are
        # restored after it, and a stop signal received meanwhile takes effect once it is done
        with signals_deferred():
            try:
                if engine.address is not None:
                    ray.init(address=engine.address, **options)
                else:
                    # the workers of a Ray started here import fmae from where this process does; no
                    # --ray-cpus: Ray counts the machine's CPUs
                    ray.init(num_cpus=engine.cpus or None, runtime_env={"env_vars": {"PYTHONPATH": path}},
                             **options)
                started = True
            except SystemExit as exc:  # SIGTERM during the init, which Ray's handler turns into sys.exit
                with contextlib.suppress(Exception):
                    ray.shutdown()
                if exc.code == signal.SIGTERM:
                    raise Stopped(signal.SIGTERM) from None
                raise
            except Exception as exc:  # noqa: BLE001 - ConnectionError, RuntimeError, ray's own: one line
                where = f"the Ray cluster at {engine.address}" if engine.address else "a local Ray"
                raise FmaeError(f"--engine ray could not start or join {where}: {' '.join(str(exc).split())}; "
                                "check the address (`ray status`) or run without --ray-address") from None
        yield ray
    finally:
        if started:
            ray.shutdown()


def map_in_order(engine: Engine, task: Callable[[T], R], items: Iterable[T]) -> Iterator[R]:
    """`task(item)` for each of `items` as Ray tasks (retried by Ray when a worker dies), the results
    yielded in the order of `items`, with a bounded number in flight so the driver's memory stays flat
    (`items` is read lazily, that many ahead).
    `task` must be importable on the workers (a module-level function of fmae)."""
    with _joined(engine) as ray:
        remote = ray.remote(num_cpus=1, max_retries=TASK_RETRIES)(task)
        window = max(2, IN_FLIGHT_PER_CPU * int(ray.cluster_resources().get("CPU", 1)))
        yield from _in_order(ray, remote.remote, items, window)


class _Holder:
    """A Ray actor's state: what `make()` built once (a loaded model), applied to each item sent."""

    def __init__(self, make: Callable[[], Callable[[Any], Any]]) -> None:
        self.apply = make()

    def pid(self) -> int:
        """The actor's process id (the fault tests kill it)."""
        return os.getpid()

    def run(self, item: Any) -> Any:
        """`apply(item)` on this actor."""
        return self.apply(item)


def actor_count(ray: Any, actors: int, gpus_per_actor: float) -> int:
    """`actors`, or when 0 as many as the cluster holds: one per GPU share with `gpus_per_actor`, else
    one per CPU; FmaeError when the cluster has fewer GPUs than one actor asks for."""
    resources = ray.cluster_resources()
    if gpus_per_actor > 0:
        fits = int(resources.get("GPU", 0) // gpus_per_actor)
        if fits < 1:
            raise FmaeError(f"--num-gpus-per-actor {gpus_per_actor:g}: the Ray cluster has "
                            f"{resources.get('GPU', 0):g} GPU(s); leave the option out to run on CPUs")
        return actors or fits
    return actors or max(1, int(resources.get("CPU", 1)))


def map_on_actors(engine: Engine, make: Callable[[], Callable[[T], R]], items: Iterable[T], *, actors: int = 0,
                  gpus_per_actor: float = 0.0, on_actors: Callable[[list[int]], None] | None = None) -> Iterator[R]:
    """`make()` once per Ray actor (a model loaded once per actor, not per item), then each item of
    `items` through one actor's `make()` result, round robin, yielded in the order of `items`. An actor
    whose process dies is restarted (its `make()` again) and its items retried, up to TASK_RETRIES times.
    `actors`: how many (0: `actor_count`); `gpus_per_actor`: each actor's GPU share (0: CPU only);
    `on_actors(pids)`: told the actors' process ids once they are up. `items` is read lazily, a bounded
    number ahead, so the driver's memory stays flat."""
    with _joined(engine) as ray:
        count = actor_count(ray, actors, gpus_per_actor)
        holder = ray.remote(num_cpus=1, num_gpus=gpus_per_actor,
                            max_restarts=TASK_RETRIES, max_task_retries=TASK_RETRIES)(_Holder)
        pool = [holder.remote(make) for _ in range(count)]
        try:
            if on_actors is not None:
                on_actors(_get(ray, [actor.pid.remote() for actor in pool]))
            turn = iter(range(1 << 62))
            yield from _in_order(ray, lambda item: pool[next(turn) % count].run.remote(item), items,
                                 max(2, IN_FLIGHT_PER_ACTOR * count))
        finally:
            for actor in pool:
                with contextlib.suppress(Exception):
                    ray.kill(actor, no_restart=True)


def _get(ray: Any, ref: Any, getter: ThreadPoolExecutor | None = None) -> Any:
    """`ray.get(ref)` waited for in another thread: this one waits on a Python lock, where Ctrl-C and
    SIGTERM raise as they do in a local run (inside ray.get, Ray's own signal check would print and
    drop the exception the stop handler raises). A task lost beyond its retries is FmaeError."""
    if getter is None:
        with ThreadPoolExecutor(max_workers=1, thread_name_prefix="fmae-ray-get") as own:
            return _get(ray, ref, own)
    try:
        return getter.submit(ray.get, ref).result()
    except ray.exceptions.RayError as exc:  # a worker lost beyond its retries, a node gone
        raise FmaeError(f"a Ray task failed ({type(exc).__name__}: {_first_line(exc)}); the batch being "
                        "written was not committed, earlier ones were: run the same command again to go on"
                        ) from None


def _in_order(ray: Any, submit: Callable[[T], Any], items: Iterable[T], window: int) -> Iterator[Any]:
    """The results of `submit(item)` (an object ref) for each of `items`, in their order, at most
    `window` submitted ahead; the refs still in flight are cancelled when the caller stops early."""
    in_flight: deque = deque()
    getter = ThreadPoolExecutor(max_workers=1, thread_name_prefix="fmae-ray-get")
    try:
        for item in items:
            in_flight.append(submit(item))
            if len(in_flight) >= window:
                result = _get(ray, in_flight[0], getter)
                in_flight.popleft()
                yield result
        while in_flight:
            result = _get(ray, in_flight[0], getter)
            in_flight.popleft()
            yield result
    finally:
        getter.shutdown(wait=False)
        for ref in in_flight:  # a stopped run (Ctrl-C, a full disk) leaves no task reading
            with contextlib.suppress(Exception):
                ray.cancel(ref, force=True)

def _first_line(exc: BaseException) -> str:
    lines = [line.strip() for line in str(exc).splitlines() if line.strip()]
    return lines[0] if lines else "no message"
