"""Run a list of independent jobs as Ray tasks: the only module importing ``ray``.

A :class:`Job` is one directory-in / directory-out step (a synth, pose, train or eval step, one
study row, one benchmark case) given as the command that runs it. Every step already skips itself
when its output is up to date, takes over the lock of a writer that died and writes atomically, so
a job can be run again at any time: that is what makes a batch resumable and its retries safe.

How a batch runs (where, dependencies, resuming, resources, failures, orphans, logs) is
documented at :func:`run_jobs`; :func:`plan_lines` prints a plan without running it.
"""

from __future__ import annotations

import dataclasses
import functools
import importlib.util
import logging
import os
import socket
import subprocess
import sys
import time
import uuid
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path

from pipeline.core.errors import NerflabError
from pipeline.core.fsutil import write_json_atomic

log = logging.getLogger(__name__)

PR_SET_PDEATHSIG = 1  # prctl option: signal delivered to this process when its parent thread dies
# A step is started through this launcher instead of a preexec_fn (not safe in a process with
# threads, as a Ray worker is): it asks for SIGKILL at its parent's death, checks that the parent
# (argv[1]) did not die before that took effect, and execs the step's command (the request survives
# the exec).
DIE_WITH_PARENT = f"""
import ctypes, os, signal, sys
prctl = getattr(ctypes.CDLL(None), "prctl", None)  # Linux only; elsewhere the step just runs
if prctl is not None:
    prctl({PR_SET_PDEATHSIG}, signal.SIGKILL, 0, 0, 0)
if os.getppid() != int(sys.argv[1]):
    os._exit(1)
os.execvp(sys.argv[2], sys.argv[2:])
"""
THREAD_VARS = ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS", "NUMEXPR_NUM_THREADS")
LOG_TAIL_CHARS = 2000  # characters of a failed job's log kept in the summary
EMBEDDED_NODE_IP = "127.0.0.1"  # the node address of the embedded local Ray
# Ray (2.61) turns a node address of 127.0.0.1 into the machine's routable one, and then listens on
# every interface, unless it is told it runs no cluster: this variable at "0", read when ray is
# imported (and by every process it starts), makes every socket of the embedded Ray loopback only.
RAY_CLUSTER_VAR = "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"


class BatchError(NerflabError):
    """A batch that cannot be run as given (duplicate or unknown job names, a cycle, Ray not
    starting)."""


class JobFailed(RuntimeError):
    """A job's command exited non-zero (raised inside the task, so that Ray retries it)."""


@dataclass(frozen=True)
class Job:
    """One step of a batch, as the command that runs it."""

    name: str  # unique within the batch; its log is LOG_DIR/NAME.log ("/" becomes "__")
    argv: tuple[str, ...]  # the command (argv[0] an executable); relative paths resolve against cwd
    cwd: str  # working directory of the command (on a cluster: the same path on every node)
    deps: tuple[str, ...] = ()  # names of jobs that must succeed (or be up to date) first
    num_cpus: float = 1.0  # CPUs the task reserves; the step's thread count follows
    num_gpus: float = 0.0  # GPUs the task reserves where the cluster has any (else 0, logged)
    done: Callable[[], bool] | None = (
        None  # True when the job's output is up to date (None: always run it)
    )
    resume_dir: str | None = (
        None  # a partial output an interrupted attempt leaves (a checkpoints folder) ...
    )
    resume_args: tuple[str, ...] = ()  # ... and the arguments added to argv when it exists
    estimate_s: float | None = (
        None  # estimated seconds of work (plans only; never used to schedule)
    )
    on_done: Callable[[], None] | None = (
        None  # called by the driver after the job succeeded (records what made its output)
    )


@dataclass(frozen=True)
class BatchConfig:
    """Where and how a batch runs."""

    log_dir: Path  # per-job logs and batch.json
    address: str | None = None  # Ray cluster address; None: RAY_ADDRESS, else an embedded local Ray
    workers: int | None = (
        None  # most jobs at once (None: as many as the resources allow); 1: no Ray
    )
    max_retries: int = 2  # further attempts of a failed job
    num_cpus: int | None = None  # CPUs of the embedded Ray (None: os.cpu_count())
    num_gpus: int | None = None  # GPUs of the embedded Ray (None: Ray's detection)
    temp_dir: str | None = None  # the embedded Ray's session directory (None: Ray's default)


@dataclass
class JobResult:
    """What became of one job (``status``: done, up to date, failed or skipped)."""

    name: str
    status: str
    attempts: int = 0  # attempts started in this batch (read from the headers in its log)
    seconds: float | None = None  # wall time of the successful attempt
    node: str | None = None  # Ray node id (``local`` without Ray)
    host: str | None = None
    pid: int | None = None  # the process that ran the step's command (a Ray worker, or this one)
    error: str | None = None  # why it failed or was skipped, with the tail of its log
    log: str | None = None


@dataclass
class BatchResult:
    """Every job's result, with the batch's mode and wall time."""

    jobs: list[JobResult]
    mode: str  # "ray embedded", "ray ADDRESS" or "no ray"
    wall_s: float
    startup_s: float  # seconds to start or join Ray (0 without Ray)
    batch_id: str = ""
    nodes: dict = field(default_factory=dict)  # node id -> {"host", "cpus", "gpus"}

    @property
    def failed(self) -> list[JobResult]:
        return [j for j in self.jobs if j.status in ("failed", "skipped")]

    @property
    def exit_code(self) -> int:
        return 1 if self.failed else 0


# --- pure helpers ---------------------------------------------------------------------------------


def marker_exists(path: str | os.PathLike) -> Callable[[], bool]:
    """A ``Job.done`` check: the job is finished when the file ``path`` exists."""
    return functools.partial(os.path.exists, os.fspath(path))


def log_name(job_name: str) -> str:
    """The log file name of a job (``default/train-fast`` -> ``default__train-fast.log``)."""
    return job_name.replace(os.sep, "__").replace(" ", "_") + ".log"


def thread_env(num_cpus: float, base: dict | None = None) -> dict:
    """``base`` (default ``os.environ``) with every thread-count variable set to the job's CPUs (at
    least 1)."""
    env = dict(os.environ if base is None else base)
    n = str(max(1, int(num_cpus)))
    env.update({k: n for k in THREAD_VARS})
    return env


def ordered(jobs: Iterable[Job]) -> list[Job]:
    """``jobs`` in an order where every job follows its dependencies (stable otherwise).

    Raises:
        BatchError: a name used twice, a dependency that names no job, or a cycle.
    """
    jobs = list(jobs)
    by_name: dict[str, Job] = {}
    for j in jobs:
        if j.name in by_name:
            raise BatchError(f"job {j.name!r} appears twice in the batch")
        by_name[j.name] = j
    for j in jobs:
        missing = [d for d in j.deps if d not in by_name]
        if missing:
            raise BatchError(
                f"job {j.name!r} depends on {', '.join(map(repr, missing))}, which is not in the "
                "batch"
            )
    out, state = [], {}

    def visit(j: Job, path: tuple[str, ...]) -> None:
        if state.get(j.name) == "done":
            return
        if state.get(j.name) == "visiting":
            raise BatchError(
                f"jobs depend on each other in a cycle: {' -> '.join(path + (j.name,))}"
            )
        state[j.name] = "visiting"
        for d in j.deps:
            visit(by_name[d], path + (j.name,))
        state[j.name] = "done"
        out.append(j)

    for j in jobs:
        visit(j, ())
    return out


def attempt_argv(job: Job) -> list[str]:
    """The command of the next attempt: ``argv``, plus ``resume_args`` when a partial output
    exists."""
    resume = job.resume_dir is not None and os.path.isdir(job.resume_dir)
    return list(job.argv) + (list(job.resume_args) if resume else [])


def count_attempts(log_path: Path, batch_id: str) -> int:
    """Attempts of batch ``batch_id`` recorded in a job's log (one header line each)."""
    try:
        text = log_path.read_text(errors="replace")
    except OSError:
        return 0
    return sum(1 for line in text.splitlines() if line.startswith(f"=== batch {batch_id} attempt"))


def log_tail(log_path: Path, chars: int = LOG_TAIL_CHARS) -> str:
    try:
        return log_path.read_text(errors="replace")[-chars:]
    except OSError:
        return ""


# --- running one attempt (in a Ray worker, or in this process) ------------------------------------


def die_with_parent(argv: list[str]) -> list[str]:
    """``argv`` run through :data:`DIE_WITH_PARENT`: the step is killed when this process dies."""
    return [sys.executable, "-c", DIE_WITH_PARENT, str(os.getpid()), *argv]


def run_attempt(
    argv: list[str], cwd: str, log_path: str, num_cpus: float, batch_id: str, node: str = "local"
) -> dict:
    """Run one attempt of a job's command, its output appended to ``log_path``; what ran where.

    Raises:
        JobFailed: the command exited non-zero (or was killed); the message names the exit status.
    """
    Path(log_path).parent.mkdir(parents=True, exist_ok=True)
    host, t0 = socket.gethostname(), time.perf_counter()
    with open(log_path, "a") as f:
        f.write(
            f"=== batch {batch_id} attempt on {host} (node {node}) pid {os.getpid()} at "
            f"{time.strftime('%Y-%m-%d %H:%M:%S')}: {' '.join(argv)}\n"
        )
        f.flush()
        proc = subprocess.Popen(
            die_with_parent(argv),
            cwd=cwd,
            stdout=f,
            stderr=subprocess.STDOUT,
            stdin=subprocess.DEVNULL,
            env=thread_env(num_cpus),
        )
        rc = proc.wait()
        seconds = time.perf_counter() - t0
        f.write(f"=== exit status {rc} after {seconds:.1f} s\n")
    if rc != 0:
        raise JobFailed(
            f"exit status {rc} ({'killed by signal ' + str(-rc) if rc < 0 else 'an error'})"
        )
    return {
        "seconds": seconds,
        "host": host,
        "node": node,
        "pid": os.getpid(),
        "step_pid": proc.pid,
    }


def _ray_task(argv: list[str], cwd: str, log_path: str, num_cpus: float, batch_id: str) -> dict:
    """The body of a Ray task: one attempt, on whichever node Ray chose."""
    import ray

    return run_attempt(
        argv, cwd, log_path, num_cpus, batch_id, ray.get_runtime_context().get_node_id()
    )


# --- the driver -----------------------------------------------------------------------------------


Progress = Callable[
    [str, str, dict], None
]  # (event: submitted | done | up to date | failed | skipped, job, counts)


class _Tracker:
    """Statuses of a batch's jobs as they change, and the counts a progress bar shows."""

    def __init__(self, jobs: list[Job], cfg: BatchConfig, batch_id: str, progress: Progress | None):
        self.jobs, self.cfg, self.batch_id, self.progress = jobs, cfg, batch_id, progress
        self.results: dict[str, JobResult] = {}
        self.running: set[str] = set()

    def log_path(self, job: Job) -> Path:
        return self.cfg.log_dir / log_name(job.name)

    def counts(self) -> dict:
        c = {"total": len(self.jobs), "running": len(self.running)}
        for s in ("done", "up to date", "failed", "skipped"):
            c[s] = sum(1 for r in self.results.values() if r.status == s)
        return c

    def emit(self, event: str, name: str) -> None:
        if self.progress is not None:
            self.progress(event, name, self.counts())

    def blocked_by(self, job: Job) -> str | None:
        """The first upstream job that failed or was skipped, else None."""
        return next(
            (
                d
                for d in job.deps
                if self.results.get(d) and self.results[d].status in ("failed", "skipped")
            ),
            None,
        )

    def ready(self, job: Job) -> bool:
        return all(d in self.results for d in job.deps)

    def finish(
        self, job: Job, status: str, info: dict | None = None, error: str | None = None
    ) -> None:
        info = info or {}
        self.running.discard(job.name)
        lp = self.log_path(job)
        self.results[job.name] = JobResult(
            job.name,
            status,
            attempts=count_attempts(lp, self.batch_id),
            seconds=info.get("seconds"),
            node=info.get("node"),
            host=info.get("host"),
            pid=info.get("pid"),
            error=error,
            log=str(lp) if lp.exists() else None,
        )
        self.emit(status, job.name)

    def triage(self, job: Job) -> bool:
        """Settle a job without running it (upstream failed, or up to date); True when settled."""
        up = self.blocked_by(job)
        if up is not None:
            self.finish(job, "skipped", error=f"not run: upstream job {up!r} did not succeed")
            return True
        if job.done is not None and job.done():
            self.finish(job, "up to date")
            return True
        return False

    def succeeded(self, job: Job, info: dict) -> None:
        """A job's command succeeded: its ``on_done`` runs here, in the driver, then it is done."""
        if job.on_done is not None:
            job.on_done()
        self.finish(job, "done", info)

    def failure(self, job: Job, err: BaseException) -> None:
        tail = log_tail(self.log_path(job))
        msg = f"{type(err).__name__}: {_first_line(err)}"
        self.finish(
            job,
            "failed",
            error=msg + (f"\n--- last lines of {self.log_path(job)} ---\n{tail}" if tail else ""),
        )


def _first_line(err: BaseException) -> str:
    """The one line of an error that says what happened (Ray wraps a task's error in a
    traceback)."""
    cause = getattr(err, "cause", None)
    if isinstance(cause, BaseException) and cause is not err:
        return _first_line(cause)
    lines = [ln for ln in str(err).strip().splitlines() if ln.strip()]
    return lines[-1] if lines else repr(err)


def ray_installed(cfg: BatchConfig) -> bool:
    """Whether Ray can be imported; where it cannot, a batch runs its jobs in this process (one
    log line says so), and one for a cluster (``cfg.address`` or ``RAY_ADDRESS``) is refused.

    Raises:
        BatchError: a cluster was named and Ray is not installed."""
    if importlib.util.find_spec("ray") is not None:
        return True
    how = "install it with: pip install 'nerflab[ray]'"
    address = cfg.address or os.environ.get("RAY_ADDRESS")
    if address:
        raise BatchError(f"Ray cluster {address}: Ray is not installed here; {how}")
    log.warning("Ray is not installed (%s): running the jobs one after the other here", how)
    return False


def run_jobs(
    jobs: Iterable[Job], cfg: BatchConfig, progress: Progress | None = None
) -> BatchResult:
    """Run ``jobs``; every job's result, and ``batch.json`` in ``cfg.log_dir``.

    * **Where.** ``BatchConfig.address`` (or ``RAY_ADDRESS``) names an existing cluster (``auto``,
      ``HOST:PORT``, ``ray://HOST:PORT``); without one an embedded local Ray is started for the
      batch (CPUs = the machine's cores, no dashboard, quiet logs) and shut down after it.
      ``BatchConfig.workers == 1`` runs no Ray at all: the jobs one after the other from this
      process (the same commands, the same logs and summary), for debugging and where Ray cannot
      start.
    * **Dependencies.** ``Job.deps`` names upstream jobs (pose after synth, train after pose). They
      are resolved by this driver, not inside Ray: a job is submitted once every upstream job
      succeeded or was up to date; when one failed, its dependents are *skipped* (reported with the
      upstream's name) instead of failing on a missing input.
    * **Resumable.** Just before a job would be submitted its ``done`` check runs (a marker file, or
      a fingerprint comparison); a finished job is never rerun and is reported ``up to date``.
    * **Resources.** A task asks for ``Job.num_cpus`` / ``Job.num_gpus``; the step's threads follow
      its CPUs (``OMP_NUM_THREADS`` and friends, which torch follows; COLMAP stays single-threaded).
      GPUs are asked for only where the cluster has some (else the job runs on CPU, logged).
    * **Failures.** A failed job (non-zero exit, or its worker killed) is retried ``max_retries``
      times; when it still fails, the batch completes the rest and the summary carries its error and
      the tail of its log; the batch's exit status is then non-zero.
    * **No orphans.** The step runs as a child process of the Ray worker with ``PR_SET_PDEATHSIG``
      (SIGKILL): a worker killed mid-job takes its step with it, and the retry starts from the
      step's own resumable state.
    * **Logs.** One log file per job (``LOG_DIR/NAME.log``, every attempt appended under a header
      naming the batch, host and pid) and ``batch.json``: per job its status, attempts, seconds, the
      node and host it ran on (the state API is off without a dashboard) and any error.

    Raises:
        BatchError: the jobs are not a valid batch (:func:`ordered`), or Ray could not be started or
            joined.
    """
    jobs = ordered(jobs)
    cfg.log_dir.mkdir(parents=True, exist_ok=True)
    batch_id = time.strftime("%Y%m%d-%H%M%S-") + uuid.uuid4().hex[:6]
    tracker = _Tracker(jobs, cfg, batch_id, progress)
    t0 = time.perf_counter()
    if (
        cfg.workers == 1
        or all(j.done is not None and j.done() for j in jobs)  # nothing to run: no Ray either
        or not ray_installed(cfg)
    ):
        _run_here(tracker)
        result = BatchResult(
            [tracker.results[j.name] for j in jobs],
            "no ray",
            time.perf_counter() - t0,
            0.0,
            batch_id,
            {"local": {"host": socket.gethostname(), "cpus": os.cpu_count(), "gpus": 0}},
        )
    else:
        mode, startup, nodes = _run_ray(tracker)
        result = BatchResult(
            [tracker.results[j.name] for j in jobs],
            mode,
            time.perf_counter() - t0,
            startup,
            batch_id,
            nodes,
        )
    write_summary(result, cfg.log_dir / "batch.json")
    return result


def _run_here(t: _Tracker) -> None:
    """Every job one after the other in this process (no Ray), with the same retries."""
    for job in t.jobs:
        if t.triage(job):
            continue
        t.running.add(job.name)
        t.emit("submitted", job.name)
        for attempt in range(t.cfg.max_retries + 1):
            try:
                info = run_attempt(
                    attempt_argv(job), job.cwd, str(t.log_path(job)), job.num_cpus, t.batch_id
                )
            except (JobFailed, OSError) as e:
                if attempt == t.cfg.max_retries:
                    t.failure(job, e)
                continue
            t.succeeded(job, info)
            break


def host_port(address: str) -> tuple[str, int] | None:
    """``(host, port)`` of ``HOST:PORT`` or ``ray://HOST:PORT``; None for ``auto`` or anything
    else."""
    rest = address.removeprefix("ray://")
    host, _, port = rest.rpartition(":")
    return (host.strip("[]"), int(port)) if host and port.isdigit() else None


def check_reachable(address: str, timeout_s: float = 10.0) -> None:
    """Refuse at once a cluster address nothing answers at (Ray itself keeps retrying for
    minutes)."""
    hp = host_port(address)
    if hp is None:
        return
    try:
        socket.create_connection(hp, timeout=timeout_s).close()
    except OSError as e:
        raise BatchError(
            f"no Ray cluster answers at {address} ({e.strerror or e}); start its head node "
            "first, or give the address the head printed"
        ) from e


def loopback_only() -> dict:
    """Make the Ray this process starts bind and advertise 127.0.0.1 only (:data:`RAY_CLUSTER_VAR`,
    also where ray was imported already); what to give :func:`restore_network` afterwards."""
    saved = {"env": os.environ.get(RAY_CLUSTER_VAR), "constant": None}
    os.environ[RAY_CLUSTER_VAR] = "0"
    constants = sys.modules.get("ray._private.ray_constants")
    if constants is not None and hasattr(constants, "ENABLE_RAY_CLUSTER"):
        saved["constant"] = constants.ENABLE_RAY_CLUSTER
        constants.ENABLE_RAY_CLUSTER = False
    return saved


def restore_network(saved: dict) -> None:
    """Undo :func:`loopback_only` (once the embedded Ray is shut down)."""
    if saved["env"] is None:
        os.environ.pop(RAY_CLUSTER_VAR, None)
    else:
        os.environ[RAY_CLUSTER_VAR] = saved["env"]
    constants = sys.modules.get("ray._private.ray_constants")
    if constants is not None and saved["constant"] is not None:
        constants.ENABLE_RAY_CLUSTER = saved["constant"]


def connect(cfg: BatchConfig):
    """Join the cluster at ``cfg.address`` / ``RAY_ADDRESS``, else start an embedded local Ray
    that binds and advertises 127.0.0.1 only (:func:`loopback_only`; undone by the caller with
    :func:`restore_network` after ``ray.shutdown``, or here when Ray does not start).

    Returns ``(mode, started, seconds, saved)``: ``started`` is True when this process started Ray
    (and so shuts it down); ``saved`` is :func:`loopback_only`'s answer (None when joining).
    """
    address = cfg.address or os.environ.get("RAY_ADDRESS") or None
    saved = None if address else loopback_only()
    import ray

    # Ray's C++ components log to stderr at INFO unless told otherwise; a batch's own output is its
    # bar.
    os.environ.setdefault("RAY_BACKEND_LOG_LEVEL", "error")
    t0 = time.perf_counter()
    try:
        if address:
            check_reachable(address)
            ray.init(address=address, log_to_driver=False, logging_level=logging.WARNING)
        else:
            ray.init(
                # the embedded cluster is this machine's alone: its node address is loopback
                # (docs/cluster.md says what a cluster of your own exposes)
                _node_ip_address=EMBEDDED_NODE_IP,
                num_cpus=cfg.num_cpus or os.cpu_count(),
                num_gpus=cfg.num_gpus,
                include_dashboard=False,
                log_to_driver=False,
                logging_level=logging.WARNING,
                _temp_dir=cfg.temp_dir,
            )
    except BatchError:
        raise
    except (
        Exception
    ) as e:  # Ray raises ConnectionError, RuntimeError, ValueError... for the same "cannot start"
        if saved is not None:
            restore_network(saved)
        where = f"the Ray cluster at {address}" if address else "an embedded local Ray"
        raise BatchError(
            f"{where} could not be {'joined' if address else 'started'} ({type(e).__name__}: "
            f"{_first_line(e)}); run the jobs without Ray, one after the other, instead"
        ) from e
    mode = f"ray {address}" if address else "ray embedded"
    return mode, not address, time.perf_counter() - t0, saved


def cluster_nodes() -> dict:
    """node id -> {host, address, cpus, gpus} of the live nodes of the connected cluster."""
    import ray

    return {
        n["NodeID"]: {
            "host": n.get("NodeManagerHostname"),
            "address": n.get("NodeManagerAddress"),
            "cpus": n.get("Resources", {}).get("CPU", 0),
            "gpus": n.get("Resources", {}).get("GPU", 0),
        }
        for n in ray.nodes()
        if n.get("Alive")
    }


def _run_ray(t: _Tracker) -> tuple[str, float, dict]:
    mode, started, startup, saved = connect(t.cfg)
    import ray

    try:
        nodes = cluster_nodes()
        have_gpu = ray.cluster_resources().get("GPU", 0) > 0
        task = ray.remote(_ray_task)
        pending: dict = {}  # object ref -> job
        waiting = list(t.jobs)
        limit = t.cfg.workers or len(t.jobs)
        cpus = ray.cluster_resources().get("CPU", 0)
        while waiting or pending:
            for job in list(waiting):
                if len(pending) >= limit:
                    break
                if not t.ready(job):
                    continue
                # Submit what the cluster can start now, so that "running" means running and each
                # job's up-to-date check happens just before it starts (one job is always allowed,
                # however large).
                if pending and sum(j.num_cpus for j in pending.values()) + job.num_cpus > cpus:
                    break
                waiting.remove(job)
                if t.triage(job):
                    continue
                gpus = job.num_gpus if have_gpu else 0.0
                if job.num_gpus and not have_gpu:
                    log.warning("%s: the cluster has no GPU; it runs on CPU", job.name)
                ref = task.options(
                    num_cpus=job.num_cpus,
                    num_gpus=gpus,
                    max_retries=t.cfg.max_retries,
                    retry_exceptions=True,
                    name=job.name,
                ).remote(attempt_argv(job), job.cwd, str(t.log_path(job)), job.num_cpus, t.batch_id)
                pending[ref] = job
                t.running.add(job.name)
                t.emit("submitted", job.name)
            if not pending:
                continue  # every waiting job was settled without running; look again
            finished, _ = ray.wait(list(pending), num_returns=1)
            for ref in finished:
                job = pending.pop(ref)
                try:
                    info = ray.get(ref)
                # the task's JobFailed, a killed worker, ...: all reported
                except Exception as e:  # noqa: BLE001
                    t.failure(job, e)
                else:
                    t.succeeded(job, info)
    finally:
        if started:
            ray.shutdown()
        if saved is not None:
            restore_network(saved)
    return mode, startup, nodes


# --- the summary ----------------------------------------------------------------------------------


def summary_dict(result: BatchResult) -> dict:
    return {
        "batch_id": result.batch_id,
        "mode": result.mode,
        "wall_s": round(result.wall_s, 3),
        "startup_s": round(result.startup_s, 3),
        "nodes": result.nodes,
        "counts": {
            s: sum(1 for j in result.jobs if j.status == s)
            for s in ("done", "up to date", "failed", "skipped")
        },
        "jobs": [dataclasses.asdict(j) for j in result.jobs],
    }


def write_summary(result: BatchResult, path: Path) -> None:
    write_json_atomic(path, summary_dict(result))


def summary_lines(result: BatchResult) -> list[str]:
    """One line per job and a closing line of counts; failed jobs with their error's first line."""
    lines = []
    for j in result.jobs:
        where = f" on {j.host} ({j.node[:8] if j.node else '?'})" if j.status == "done" else ""
        took = f" in {j.seconds:.1f} s" if j.seconds is not None else ""
        tries = f", {j.attempts} attempts" if j.attempts > 1 else ""
        why = f": {j.error.splitlines()[0]}" if j.error else ""
        lines.append(f"  {j.status:10s} {j.name}{took}{where}{tries}{why}")
    c = summary_dict(result)["counts"]
    lines.append(
        f"{len(result.jobs)} jobs ({result.mode}, start-up {result.startup_s:.1f} s, wall "
        f"{result.wall_s:.1f} s): " + ", ".join(f"{v} {k}" for k, v in c.items() if v)
    )
    return lines


def plan_lines(jobs: Iterable[Job], gpus_available: int | None = None) -> list[str]:
    """A plan without running it: jobs, dependencies, resources and estimated time, and the totals.

    The totals say how long the batch takes on one GPU (the GPU jobs' estimates summed) and how many
    GPUs finish it within a day, assuming the jobs spread evenly.
    """
    jobs = ordered(jobs)
    lines = [f"{'job':58s} {'cpus':>4s} {'gpus':>4s} {'estimate':>12s}  after"]
    for j in jobs:
        est = _duration(j.estimate_s) if j.estimate_s is not None else "?"
        lines.append(
            f"{j.name:58s} {j.num_cpus:4g} {j.num_gpus:4g} {est:>12s}  {', '.join(j.deps) or '-'}"
        )
    gpu_s = sum(j.estimate_s or 0 for j in jobs if j.num_gpus)
    cpu_s = sum(j.estimate_s or 0 for j in jobs if not j.num_gpus)
    longest = max((j.estimate_s or 0 for j in jobs), default=0)
    lines.append(
        f"{len(jobs)} jobs: {_duration(gpu_s)} of GPU jobs, {_duration(cpu_s)} of CPU jobs; "
        f"the longest job {_duration(longest)}"
    )
    if gpu_s:
        per_gpu_day = 86400.0
        need = max(1, -(-int(gpu_s) // int(per_gpu_day)))
        note = (
            ""
            if longest <= per_gpu_day
            else f" (but one job alone takes {_duration(longest)}: not within a day on any number)"
        )
        lines.append(f"GPUs to finish within a day: {need}{note}")
        n_gpu_jobs = sum(1 for j in jobs if j.num_gpus)
        lines.append(
            f"with {n_gpu_jobs} GPUs (one per GPU job) it takes about the longest job: "
            f"{_duration(longest)}"
        )
    if gpus_available is not None:
        lines.append(f"GPUs in the cluster now: {gpus_available}")
    return lines


def _duration(s: float) -> str:
    if s < 120:
        return f"{s:.0f} s"
    if s < 7200:
        return f"{s / 60:.0f} min"
    if s < 3 * 86400:
        return f"{s / 3600:.1f} h"
    return f"{s / 86400:.1f} days"
