"""Batches of jobs through Ray (:mod:`pipeline.orchestrate.jobs`): scheduling without Ray,
and real Ray runs.

The real-Ray tests run their Ray part in a network namespace of its own (``unshare -n``, loopback
up), where 127.0.0.1 is the only address: Ray then cannot bind or advertise any other interface.
That part is this file run as a script (``python test_distributed.py SCENARIO DIR``), which prints
one JSON line of what happened; the tests check it.
"""

from __future__ import annotations

import dataclasses
import importlib.util
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from pipeline.commands.main import main as nerflab_main
from pipeline.orchestrate import jobs as D


def _nerflab_ablation(argv):
    return nerflab_main(["ablation", *argv])


HERE = Path(__file__).resolve()

# A tiny job: record (worker pid, step pid), sleep, then write its marker atomically.
TINY_JOB = """
import json, os, sys, time
pids, marker, seconds = sys.argv[1], sys.argv[2], float(sys.argv[3])
os.makedirs(pids, exist_ok=True)
with open(os.path.join(pids, f"{os.getpid()}.json"), "w") as f:
    json.dump({"worker": os.getppid(), "step": os.getpid()}, f)
time.sleep(seconds)
if os.environ.get("FAIL_JOB") == os.path.basename(marker):
    sys.exit(3)
with open(marker + ".tmp", "w") as f:
    f.write(os.environ.get("OMP_NUM_THREADS", "?"))
os.replace(marker + ".tmp", marker)
"""


def tiny_jobs(
    root: Path, n: int, seconds: float, num_cpus: float = 1.0, deps: dict | None = None
) -> list[D.Job]:
    jobs = []
    for i in range(n):
        name = f"j{i}"
        marker = root / "out" / f"{name}.done"
        jobs.append(
            D.Job(
                name,
                (
                    sys.executable,
                    "-c",
                    TINY_JOB,
                    str(root / "pids" / name),
                    str(marker),
                    str(seconds),
                ),
                cwd=str(root),
                num_cpus=num_cpus,
                done=D.marker_exists(marker),
                deps=tuple((deps or {}).get(name, ())),
            )
        )
    (root / "out").mkdir(parents=True, exist_ok=True)
    return jobs


def step_pids(root: Path, name: str) -> list[dict]:
    d = root / "pids" / name
    return [json.loads(p.read_text()) for p in sorted(d.glob("*.json"))] if d.is_dir() else []


# --- without Ray: ordering, dependencies, retries, resumption -------------------------------------


def test_ordered_puts_dependencies_first_and_refuses_bad_batches(tmp_path):
    a = D.Job("a", ("true",), str(tmp_path))
    b = D.Job("b", ("true",), str(tmp_path), deps=("a",))
    c = D.Job("c", ("true",), str(tmp_path), deps=("b", "a"))
    assert [j.name for j in D.ordered([c, b, a])] == ["a", "b", "c"]
    with pytest.raises(D.BatchError, match="'a' appears twice"):
        D.ordered([a, a])
    with pytest.raises(D.BatchError, match="depends on 'nope'"):
        D.ordered([D.Job("x", ("true",), ".", deps=("nope",))])
    with pytest.raises(D.BatchError, match="cycle: x -> y -> x"):
        D.ordered(
            [D.Job("x", ("true",), ".", deps=("y",)), D.Job("y", ("true",), ".", deps=("x",))]
        )


def test_thread_env_follows_the_jobs_cpus():
    env = D.thread_env(3, base={"PATH": "/bin"})
    assert env["OMP_NUM_THREADS"] == "3" and env["MKL_NUM_THREADS"] == "3" and env["PATH"] == "/bin"
    assert D.thread_env(0.5, base={})["OMP_NUM_THREADS"] == "1"


def test_resume_args_only_when_a_partial_output_exists(tmp_path):
    job = D.Job(
        "t", ("train",), str(tmp_path), resume_dir=str(tmp_path / "ckpt"), resume_args=("--resume",)
    )
    assert D.attempt_argv(job) == ["train"]
    (tmp_path / "ckpt").mkdir()
    assert D.attempt_argv(job) == ["train", "--resume"]


def test_without_ray_a_failure_is_retried_reported_and_its_dependents_skipped(
    tmp_path, monkeypatch
):
    monkeypatch.setenv("FAIL_JOB", "j1.done")
    jobs = tiny_jobs(tmp_path, 3, 0.0, num_cpus=2, deps={"j2": ("j1",)})
    events = []
    res = D.run_jobs(
        jobs,
        D.BatchConfig(tmp_path / "logs", workers=1, max_retries=1),
        progress=lambda ev, name, counts: events.append((ev, name)),
    )
    st = {j.name: j for j in res.jobs}
    assert (
        st["j0"].status == "done" and st["j1"].status == "failed" and st["j2"].status == "skipped"
    )
    assert st["j1"].attempts == 2 and len(step_pids(tmp_path, "j1")) == 2  # retried once
    assert "exit status 3" in st["j1"].error and "j1.log" in st["j1"].error
    assert "upstream job 'j1'" in st["j2"].error
    assert res.exit_code == 1 and ("failed", "j1") in events
    assert (tmp_path / "out" / "j0.done").read_text() == "2"  # threads follow the job's CPUs
    saved = json.loads((tmp_path / "logs" / "batch.json").read_text())
    assert saved["counts"] == {"done": 1, "up to date": 0, "failed": 1, "skipped": 1}
    # Fixed, the batch resumes: the finished job is not rerun, the rest run now.
    monkeypatch.delenv("FAIL_JOB")
    again = D.run_jobs(jobs, D.BatchConfig(tmp_path / "logs", workers=1))
    assert [j.status for j in again.jobs] == ["up to date", "done", "done"] and again.exit_code == 0
    assert len(step_pids(tmp_path, "j0")) == 1


def test_an_address_nothing_answers_at_is_refused_at_once(tmp_path):
    if importlib.util.find_spec("ray") is None:
        pytest.skip("ray is not installed")
    port = _free_port()  # closed again: nothing listens there
    t0 = time.perf_counter()
    with pytest.raises(D.BatchError, match=f"no Ray cluster answers at 127.0.0.1:{port}"):
        D.run_jobs(
            tiny_jobs(tmp_path, 1, 0.0),
            D.BatchConfig(tmp_path / "logs", address=f"127.0.0.1:{port}"),
        )
    assert time.perf_counter() - t0 < 15
    assert D.host_port("ray://head:10001") == ("head", 10001) and D.host_port("auto") is None


def test_plan_lines_count_gpu_days(tmp_path):
    jobs = [D.Job(f"row{i}", ("true",), ".", num_gpus=1, estimate_s=10 * 3600.0) for i in range(5)]
    lines = D.plan_lines(jobs + [D.Job("synth", ("true",), ".", estimate_s=60.0)])
    assert "50.0 h of GPU jobs" in lines[-3] and lines[-2] == "GPUs to finish within a day: 3"
    assert lines[-1].startswith("with 5 GPUs") and lines[-1].endswith("10.0 h")


# --- the jobs the commands make -------------------------------------------------------------------


def test_batch_jobs_chain_each_runs_steps_and_share_a_scenes_synth_and_pose(tmp_path):
    from pipeline.orchestrate import scene_batch as batch

    jobs = {
        j.name: j
        for j in batch.pipeline_jobs(
            ["default", "glossy"], ["fast", "paper"], "colmap", tmp_path, iters=5
        )
    }
    assert len(jobs) == 2 * (2 + 2 * 2)  # per scene: synth, pose, and train + eval per preset
    train = jobs["default/train-fast-colmap"]
    assert train.deps == ("default/pose",) and jobs["default/eval-fast-colmap"].deps == (
        "default/train-fast-colmap",
    )
    assert jobs["default/train-paper-colmap"].deps == (
        "default/pose",
    )  # one pose step serves both presets
    assert train.argv[-2:] == ("--iters", "5") and "--resume" not in train.argv
    assert train.resume_dir == str(tmp_path / "default" / "nerf-fast-colmap" / "checkpoints")
    assert (
        train.num_gpus,
        jobs["default/train-paper-colmap"].num_gpus,
        jobs["default/synth"].num_gpus,
    ) == (0, 1, 0)
    assert not train.done()  # nothing written yet
    final = tmp_path / "default" / "nerf-fast-colmap" / "checkpoints" / "final.pt"
    final.parent.mkdir(parents=True)
    final.write_bytes(b"")
    # a final.pt alone is not a complete run (tests/reliability/test_stale_steps.py): it resumes
    assert not train.done() and D.attempt_argv(train)[-1] == "--resume"


def test_ablation_jobs_one_per_row_after_its_dataset_on_gpus_under_the_paper_protocol(
    tmp_path, capsys
):
    from pipeline.studies import ablation_study as ablation

    jobs = ablation.study_jobs(tmp_path, "paper", ["default", "glossy", "multi"], ("paper", "fast"))
    rows = [j for j in jobs if not j.name.startswith("data/")]
    assert len(jobs) == 3 + 2 * 3 * (len(ablation.ROWS) + 1)  # the complete model has 2 seeds
    assert all(j.num_gpus == 1 and j.deps[0].startswith("data/") and j.estimate_s > 0 for j in rows)
    assert not rows[0].done()  # no dataset yet
    assert (
        _nerflab_ablation(["--protocol", "paper", "--out", str(tmp_path / "a"), "--dry-run"]) == 0
    )
    out = capsys.readouterr().out
    assert (
        "GPUs to finish within a day" in out and "63 jobs" in out and not (tmp_path / "a").exists()
    )
    cpu = ablation.study_jobs(tmp_path, "cpu", ["default"], ("fast",))
    assert all(j.num_gpus == 0 for j in cpu)


def test_tradeoff_and_bench_jobs_take_every_core(tmp_path):
    from pipeline.benchmarks import regression as bench
    from pipeline.studies import tradeoff_study as tradeoff

    jobs = tradeoff.study_jobs(
        tradeoff.Study(tmp_path, ["default"], 64, tradeoff.PLANS["quick"], 2, "steps")
    )
    assert [j.name for j in jobs] == [
        "data/default",
        "default/fast",
        "default/fast-fixed",
        "default/paper-small",
    ]
    assert {j.num_cpus for j in jobs} == {float(os.cpu_count())}
    assert "--result" in jobs[1].argv and not jobs[1].done()
    assert [j.name for j in bench.case_jobs(tmp_path)] == [
        f"case/{bench.case_name(c)}" for c in bench.SUITE
    ]


FAKE_CASE = """
import json, sys
json.dump({"psnr": 28.0, "ssim": 0.9, "pose_rot_deg": None, "box_side": 1.7, "synth_s": 8.0, \
"pose_s": None,
           "train_s": 40.0, "render_s": 0.2}, open(sys.argv[1], "w"))
"""


def test_the_benchmark_driver_reads_each_cases_figures_and_misses_a_failed_one(
    tmp_path, monkeypatch
):
    from pipeline.benchmarks import regression as bench

    real_jobs = bench.case_jobs

    def fake_jobs(out, cpus=None):
        jobs = [
            D.Job(
                j.name,
                (sys.executable, "-c", FAKE_CASE, str(bench.case_result_path(out, c))),
                str(out),
            )
            for j, c in zip(real_jobs(out, cpus), bench.SUITE)
        ]
        jobs[-1] = dataclasses.replace(jobs[-1], argv=(sys.executable, "-c", "raise SystemExit(4)"))
        for c in bench.SUITE:
            bench.case_result_path(out, c).parent.mkdir(parents=True, exist_ok=True)
        return jobs

    monkeypatch.setattr(bench, "case_jobs", fake_jobs)
    monkeypatch.setattr(bench, "reference_workload", lambda: 0.5)
    stale = bench.case_result_path(tmp_path, bench.SUITE[-1])
    stale.parent.mkdir(parents=True)
    stale.write_text("{}")  # a figure of an earlier run is never read
    run = bench.run_suite_batch(
        tmp_path, D.BatchConfig(tmp_path / "logs", workers=1, max_retries=0)
    )
    names = [bench.case_name(c) for c in bench.SUITE]
    assert list(run["cases"]) == names[:-1] and run["cases"][names[0]]["train_ratio"] == 80.0
    lines, failed = bench.compare(
        run,
        {
            "cases": {n: {"psnr": 28.0} for n in names},
            "tolerance": {n: {"psnr": 0.3} for n in names},
        },
    )
    assert failed and any(names[-1] in ln and "missing" in ln for ln in lines)


def test_a_tradeoff_configuration_is_kept_only_with_its_fingerprint(tmp_path):
    from pipeline.core.fsutil import write_json_atomic
    from pipeline.studies import tradeoff_study as tradeoff

    data = tradeoff.data_dir(tmp_path, "default", 64)
    data.mkdir(parents=True)
    (data / "meta.json").write_text(json.dumps({"fingerprint": "synth-fp"}))
    args = (tmp_path, "default", "fast", [20.0, 45.0], 64, 2, "steps")
    assert tradeoff.kept_result(*args) is None
    key = tradeoff.result_key("fast", [20.0, 45.0], data, 2, "steps")
    write_json_atomic(
        tradeoff.result_path(tmp_path, "default", "fast"), {"key": key, "result": {"rows": []}}
    )
    assert tradeoff.kept_result(*args) == {"rows": []} and tradeoff.has_kept_result(*args)
    assert not tradeoff.has_kept_result(
        tmp_path, "default", "fast", [20.0, 60.0], 64, 2, "steps"
    )  # budgets
    assert not tradeoff.has_kept_result(
        tmp_path, "default", "fast", [20.0, 45.0], 64, 3, "steps"
    )  # test views
    # A plan's budgets are ints where the job that trained them parsed floats from its command line.
    assert tradeoff.kept_result(tmp_path, "default", "fast", [20, 45], 64, 2, "steps") == {
        "rows": []
    }
    (data / "meta.json").write_text(json.dumps({"fingerprint": "re-rendered"}))
    assert not tradeoff.has_kept_result(*args)


# --- with a real Ray, in a network namespace of its own -------------------------------------------


def _netns_available() -> str | None:
    """None when ``unshare -n`` with loopback works here, else why not."""
    if importlib.util.find_spec("ray") is None:
        return "ray is not installed (pip install ray)"
    if shutil.which("unshare") is None or shutil.which("ip") is None:
        return "unshare or ip not found: Ray tests need a network namespace of their own"
    p = subprocess.run(
        ["unshare", "-n", "sh", "-c", "ip link set lo up"],
        capture_output=True,
        text=True,
        check=False,
    )
    if p.returncode != 0:
        return (
            f"unshare -n is not permitted here ({p.stderr.strip()}): "
            "Ray must not bind non-loopback addresses"
        )
    return None


def run_scenario(name: str, root: Path, timeout: float) -> dict:
    why = _netns_available()
    if why:
        pytest.skip(why)
    cmd = [
        "unshare",
        "-n",
        "sh",
        "-c",
        'ip link set lo up && exec "$0" "$@"',
        sys.executable,
        str(HERE),
        name,
        str(root),
    ]
    try:
        p = subprocess.run(
            cmd,
            capture_output=True,
            text=True,
            timeout=timeout,
            start_new_session=True,
            check=False,
        )
    except subprocess.TimeoutExpired as e:
        pytest.fail(f"scenario {name} ran past {timeout} s; output:\n{e.stdout}\n{e.stderr}")
    lines = [ln for ln in p.stdout.splitlines() if ln.startswith("{")]
    if p.returncode != 0 or not lines:
        pytest.fail(
            f"scenario {name} exited {p.returncode}:\n{p.stdout[-3000:]}\n{p.stderr[-3000:]}"
        )
    out = json.loads(lines[-1])
    if out.get("skip"):
        pytest.skip(out["skip"])
    return out


@pytest.mark.slow
def test_a_killed_worker_leaves_no_orphan_and_the_batch_completes_and_resumes(tmp_path):
    r = run_scenario("fault", tmp_path, timeout=170)
    assert r["killed_worker"] and r["orphan_gone"], r
    first = {j["name"]: j for j in r["first"]["jobs"]}
    assert all(j["status"] == "done" for j in first.values()), first
    assert first["j1"]["attempts"] == 2  # the killed attempt and its retry
    assert all((tmp_path / "out" / f"j{i}.done").exists() for i in range(4))
    assert r["second"]["counts"] == {"done": 0, "up to date": 4, "failed": 0, "skipped": 0}
    assert r["step_starts_after_second_run"] == r["step_starts_after_first_run"]  # nothing reran
    assert r["first"]["startup_s"] < 30


@pytest.mark.slow
def test_a_two_node_cluster_on_loopback_runs_jobs_on_both_nodes(tmp_path):
    r = run_scenario("cluster", tmp_path, timeout=230)
    jobs = r["batch"]["jobs"]
    assert all(j["status"] == "done" for j in jobs), jobs
    assert len({j["node"] for j in jobs}) == 2, jobs
    assert len(r["batch"]["nodes"]) == 2 and all(
        n["address"] == "127.0.0.1" for n in r["batch"]["nodes"].values()
    )
    assert r["leftover_pids"] == [], r


# --- the scenarios (run inside the namespace) -----------------------------------------------------


def _zombie_or_gone(pid: int) -> bool:
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] in ("Z", "X")
    except (OSError, IndexError):
        return True


def scenario_fault(root: Path) -> dict:
    """4 jobs of 3 s on 2 CPUs; the worker running j1 is SIGKILLed mid-job; then the batch again."""
    jobs = tiny_jobs(root, 4, 3.0)
    info = {"killed_worker": None, "orphan_gone": None}

    def killer():
        deadline = time.time() + 60
        while time.time() < deadline and not step_pids(root, "j1"):
            time.sleep(0.05)
        pids = step_pids(root, "j1")
        if not pids:
            return
        time.sleep(0.5)  # mid-job
        os.kill(pids[0]["worker"], signal.SIGKILL)
        info["killed_worker"] = pids[0]["worker"]
        t0 = time.time()
        while time.time() - t0 < 10 and not _zombie_or_gone(pids[0]["step"]):
            time.sleep(0.05)
        info["orphan_gone"] = _zombie_or_gone(pids[0]["step"])

    th = threading.Thread(target=killer, daemon=True)
    th.start()
    cfg = D.BatchConfig(root / "logs", num_cpus=2, max_retries=2, temp_dir=_short_temp())
    first = D.run_jobs(jobs, cfg)
    th.join(15)
    info["step_starts_after_first_run"] = sum(len(step_pids(root, j.name)) for j in jobs)
    second = D.run_jobs(jobs, cfg)
    info["step_starts_after_second_run"] = sum(len(step_pids(root, j.name)) for j in jobs)
    info["first"], info["second"] = D.summary_dict(first), D.summary_dict(second)
    return info


def _short_temp() -> str:
    """A short session directory (Ray's socket paths must stay under 107 characters),
    removed at exit."""
    import atexit
    import tempfile

    path = tempfile.mkdtemp(prefix="nlray-", dir="/tmp")
    atexit.register(shutil.rmtree, path, True)
    return path


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def scenario_cluster(root: Path) -> dict:
    """A head and a second node (1 CPU each) on 127.0.0.1; 4 one-CPU jobs of 2 s must use both."""
    os.environ["RAY_AUTH_MODE"] = "token"  # the started cluster authenticates every node and client
    ray_bin = str(Path(sys.executable).with_name("ray"))
    port = _free_port()
    common = ["--node-ip-address=127.0.0.1", "--num-cpus=1", "--num-gpus=0", "--block"]
    procs = [
        subprocess.Popen(
            [
                ray_bin,
                "start",
                "--head",
                f"--port={port}",
                "--include-dashboard=false",
                f"--temp-dir={_short_temp()}",
                *common,
            ],
            start_new_session=True,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )
    ]
    address = f"127.0.0.1:{port}"
    try:
        _wait_nodes(address, 1, 60)
        procs.append(
            subprocess.Popen(
                [ray_bin, "start", f"--address={address}", *common],
                start_new_session=True,
                stdout=subprocess.DEVNULL,
                stderr=subprocess.DEVNULL,
            )
        )
        _wait_nodes(address, 2, 60)
        result = D.run_jobs(tiny_jobs(root, 4, 2.0), D.BatchConfig(root / "logs", address=address))
        out = {"batch": D.summary_dict(result)}
    finally:
        for p in reversed(procs):
            p.send_signal(signal.SIGTERM)
        for p in reversed(procs):
            try:
                p.wait(30)
            except subprocess.TimeoutExpired:
                os.killpg(p.pid, signal.SIGKILL)
                p.wait(10)
    time.sleep(2)
    out["leftover_pids"] = [p.pid for p in procs if not _group_gone(p.pid)]
    return out


def _group_gone(pgid: int) -> bool:
    """True when no live process is left in process group ``pgid``
    (one of ours, started in its own session)."""
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[2]) == pgid and fields[0] not in ("Z", "X"):
            return False
    return True


def _wait_nodes(address: str, n: int, timeout: float) -> None:
    import ray

    deadline = time.time() + timeout
    while True:
        try:
            ray.init(address=address, log_to_driver=False, logging_level="ERROR")
            alive = sum(1 for x in ray.nodes() if x.get("Alive"))
            ray.shutdown()
            if alive >= n:
                return
        except Exception:
            if time.time() > deadline:
                raise
        if time.time() > deadline:
            raise TimeoutError(f"{n} Ray nodes not up at {address} after {timeout} s")
        time.sleep(1)


# A single-threaded CPU-bound job: a fixed amount of pure-Python arithmetic, then its marker.
BUSY_JOB = """
import sys
n, marker = int(sys.argv[1]), sys.argv[2]
x = 0
for i in range(n):
    x = (x * 31 + i) % 1000003
open(marker, "w").write(str(x))
"""


def scenario_overhead(root: Path, sleep_s: float = 2.0, n: int = 8, busy: int = 30_000_000) -> dict:
    """The figures of docs/results/cluster.md: 8 sleep-like jobs one at a time without Ray and
    through a 1-CPU Ray (the per-job cost of going through Ray), and 2 single-threaded CPU-bound
    jobs one after the other without Ray and side by side through a 2-CPU Ray."""
    out = {}
    for mode, cfg in (
        ("no_ray", D.BatchConfig(root / "a" / "logs", workers=1)),
        ("ray_1cpu", D.BatchConfig(root / "b" / "logs", num_cpus=1, temp_dir=_short_temp())),
    ):
        r = D.run_jobs(tiny_jobs(root / mode, n, sleep_s), cfg)
        out[mode] = {
            "wall_s": r.wall_s,
            "startup_s": r.startup_s,
            "statuses": sorted({j.status for j in r.jobs}),
        }
    for mode, cfg in (
        ("busy_serial_no_ray", D.BatchConfig(root / "c" / "logs", workers=1)),
        (
            "busy_parallel_ray_2cpu",
            D.BatchConfig(root / "d" / "logs", num_cpus=2, temp_dir=_short_temp()),
        ),
    ):
        d = root / mode
        d.mkdir(parents=True)
        jobs = [
            D.Job(
                f"busy{i}",
                (sys.executable, "-c", BUSY_JOB, str(busy), str(d / f"busy{i}.done")),
                cwd=str(d),
                done=D.marker_exists(d / f"busy{i}.done"),
            )
            for i in range(2)
        ]
        r = D.run_jobs(jobs, cfg)
        out[mode] = {
            "wall_s": r.wall_s,
            "startup_s": r.startup_s,
            "job_s": [j.seconds for j in r.jobs],
        }
    out["per_job_overhead_s"] = (
        out["ray_1cpu"]["wall_s"] - out["ray_1cpu"]["startup_s"] - out["no_ray"]["wall_s"]
    ) / n
    out["load_avg"] = os.getloadavg()
    return out


if __name__ == "__main__":
    scenario, root = sys.argv[1], Path(sys.argv[2])
    run = {"fault": scenario_fault, "cluster": scenario_cluster, "overhead": scenario_overhead}[
        scenario
    ]
    print(json.dumps(run(root), default=str), flush=True)


def test_jobs_one_at_a_time_take_every_core_unless_told():
    import argparse
    import os

    from pipeline.commands import args as B

    p = argparse.ArgumentParser()
    B.add_ray_arguments(p)
    assert B.cpus_per_job(p.parse_args([])) == 1.0  # Ray runs jobs side by side
    assert B.cpus_per_job(p.parse_args(["--workers", "1"])) == float(
        os.cpu_count()
    )  # one at a time: every core
    assert B.cpus_per_job(p.parse_args(["--no-ray"])) == float(os.cpu_count())
    assert B.cpus_per_job(p.parse_args(["--workers", "1", "--cpus-per-job", "1"])) == 1.0  # as told


def test_batch_budgets_per_preset_reach_each_presets_training_and_typos_are_refused(tmp_path):
    import argparse

    from pipeline.commands.args import per_name, positive_float
    from pipeline.core.errors import NerflabError
    from pipeline.orchestrate import scene_batch as batch

    minutes = per_name(positive_float)("fast=2, balanced=3.5")
    assert minutes == {"fast": 2.0, "balanced": 3.5} and per_name(positive_float)("2") == 2.0
    jobs = {
        j.name: j
        for j in batch.pipeline_jobs(
            ["default"], ["fast", "balanced", "paper-small"], "colmap", tmp_path, minutes=minutes
        )
    }
    assert jobs["default/train-fast-colmap"].argv[-2:] == ("--minutes", "2.0")
    assert jobs["default/train-balanced-colmap"].argv[-2:] == ("--minutes", "3.5")
    assert (
        "--minutes" not in jobs["default/train-paper-small-colmap"].argv
    )  # unnamed: its own schedule
    with pytest.raises(NerflabError, match="balnced"):
        batch.pipeline_jobs(
            ["default"], ["fast", "balanced"], "colmap", tmp_path, minutes={"balnced": 3.0}
        )
    for bad in ("fast=0", "fast=", "=2", "fast=two"):
        with pytest.raises(argparse.ArgumentTypeError):
            per_name(positive_float)(bad)
