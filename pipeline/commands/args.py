"""argparse types shared by every stage's CLI: counts and amounts that refuse impossible values;
the option groups several commands share; and the progress bars of a long CLI call.

argparse names the flag in its error (``argument --iters: must be a positive integer (1 or more),
got 0``).
"""

from __future__ import annotations

import argparse
import contextlib
import os
import sys
from collections.abc import Callable, Iterator
from pathlib import Path

from nerf.config import PRESETS
from pipeline.orchestrate.jobs import BatchConfig, BatchError, BatchResult, Job, run_jobs


@contextlib.contextmanager
def progress_bar(
    quiet: bool, desc: str, unit: str, total: int | None = None
) -> Iterator[Callable[[int, int], None]]:
    """A tqdm bar (none when ``quiet``) for the ``with`` block, drawn from the first finished item
    on (so an input refused before any work draws none) and closed on leaving the block however it
    ends; yields the ``progress(done, total)`` callback the stages' long calls take (one call per
    finished item)."""
    from tqdm import tqdm

    bars: list = []  # made on the first finished item: a refusal before the work draws none

    def progress(done: int, n: int) -> None:
        if quiet:
            return
        if not bars:
            bars.append(tqdm(total=total, desc=desc, unit=unit))
        bars[0].total = n
        bars[0].update(1)

    try:
        yield progress
    finally:
        for bar in bars:
            bar.close()


def _whole(text: str, what: str) -> int:
    try:
        return int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be {what}, got {text!r}") from None


def positive_int(text: str) -> int:
    """An integer >= 1."""
    value = _whole(text, "a positive integer")
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be a positive integer (1 or more), got {value}")
    return value


def non_negative_int(text: str) -> int:
    """An integer >= 0 (0: never)."""
    value = _whole(text, "a whole number")
    if value < 0:
        raise argparse.ArgumentTypeError(f"must be 0 (never) or more, got {value}")
    return value


def positive_float(text: str) -> float:
    """A finite number > 0."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a positive number, got {text!r}") from None
    if not 0 < value < float("inf"):
        raise argparse.ArgumentTypeError(f"must be a positive number (more than 0), got {text}")
    return value


def per_name(
    value_type: Callable[[str], float | int],
) -> Callable[[str], float | int | dict[str, float | int]]:
    """An argparse type: one value for every item (``2``) or one per named item
    (``fast=2,balanced=3``), each checked by ``value_type``; read it with :func:`value_for`."""

    def parse(text: str) -> float | int | dict[str, float | int]:
        if "=" not in text:
            return value_type(text)
        out: dict[str, float | int] = {}
        for part in (p.strip() for p in text.split(",") if p.strip()):
            name, sep, v = part.partition("=")
            if not sep or not name.strip():
                raise argparse.ArgumentTypeError(
                    f"expected NAME=VALUE pairs separated by commas, got {part!r}"
                )
            try:
                out[name.strip()] = value_type(v.strip())
            except argparse.ArgumentTypeError as e:
                raise argparse.ArgumentTypeError(f"{name.strip()}: {e}") from None
        return out

    return parse


# --- what every subcommand shares: -q/-v, the help layout, the preset names, renamed flags --------


class HelpFormatter(argparse.RawDescriptionHelpFormatter):
    """Descriptions kept as written (their examples keep their lines); every option that has a
    default shows it, unless its help already says what the default is."""

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        if shows_default(action) and "default" not in text:
            text += " (default: %(default)s)"
        return text


def shows_default(action: argparse.Action) -> bool:
    """Whether ``action`` is an option taking a value whose default is worth showing (not a switch,
    not None, not hidden)."""
    return (
        bool(action.option_strings)
        and action.nargs != 0
        and action.help is not argparse.SUPPRESS
        and action.default not in (None, False, argparse.SUPPRESS)
    )


def add_common_arguments(p: argparse.ArgumentParser) -> None:
    """``-q/--quiet`` and ``-v/--verbose``, accepted after the subcommand as before it: their
    default is SUPPRESS here, so a ``-v`` given before the subcommand is not reset by it."""
    g = p.add_argument_group("output")
    g.add_argument(
        "-q", "--quiet", action="store_true", default=argparse.SUPPRESS, help="no progress bars"
    )
    g.add_argument(
        "-v", "--verbose", action="store_true", default=argparse.SUPPRESS, help="debug logging"
    )


def preset_names() -> list[str]:
    """The training presets, sorted (``--preset`` choices everywhere)."""
    return sorted(PRESETS)


def preset_list(text: str) -> list[str]:
    """An argparse type: comma-separated preset names, each one of :func:`preset_names`."""
    names = _split(text)
    unknown = [n for n in names if n not in preset_names()]
    if unknown or not names:
        raise argparse.ArgumentTypeError(
            f"unknown preset(s) {unknown or [text]}; choose from {', '.join(preset_names())}"
        )
    return names


def add_preset_argument(p: argparse.ArgumentParser, default: str | None = "fast", **kw) -> None:
    """``--preset`` with its choices, checked when the command line is read (before any step)."""
    p.add_argument(
        "--preset",
        choices=preset_names(),
        default=default,
        help=kw.pop("help", "training preset: the model and the budget"),
        **kw,
    )


def add_renamed(p: argparse.ArgumentParser, old: str, new: str, **kw) -> None:
    """``old``, the former name of ``new``, still accepted (flags are contracts) but not shown:
    it fills the same destination."""
    dest = kw.pop("dest", new.lstrip("-").replace("-", "_"))
    p.add_argument(old, dest=dest, default=argparse.SUPPRESS, help=argparse.SUPPRESS, **kw)


# --- the options of a whole pipeline run (``nerflab run``, ``nerflab batch``) ---------------------


def add_pipeline_arguments(
    p: argparse.ArgumentParser, out_help: str, out_default: str | None = None
) -> None:
    """The options a synth -> pose -> train -> eval run shares with a batch of them: the poses to
    train on, the output root and the synth's image size, views and samples."""
    p.add_argument(
        "--poses",
        default="colmap",
        choices=["colmap", "true"],
        help="train on COLMAP or on the true poses (default colmap)",
    )
    p.add_argument("--out", default=out_default, help=out_help)
    p.add_argument(
        "--res",
        type=positive_int,
        default=256,
        help="synth's image width = height in pixels (default 256)",
    )
    p.add_argument(
        "--views",
        type=positive_int,
        default=None,
        help="views rendered (default 40; the capture scene 48)",
    )
    p.add_argument(
        "--spp", type=positive_int, default=64, help="path-tracer samples per pixel (default 64)"
    )


# --- the options of every command whose work runs as a batch of jobs (Ray) ------------------------


def add_ray_arguments(
    p: argparse.ArgumentParser, cpus_default: float | None | str = "auto"
) -> None:
    """The options of every command whose work runs as a batch of jobs (``cpus_default`` None: every
    core; ``"auto"``: :func:`cpus_per_job`'s rule, read the value with it)."""
    if cpus_default == "auto":
        every = "1 with Ray (jobs side by side), every core with --workers 1 (one job at a time)"
        cpus_default = None
    else:
        every = "this machine's core count" if cpus_default is None else f"{cpus_default:g}"
    g = p.add_argument_group("running the jobs (Ray)")
    g.add_argument(
        "--ray-address",
        default=None,
        help="an existing Ray cluster: auto, HOST:PORT or ray://HOST:PORT (default: RAY_ADDRESS, "
        "else an embedded local Ray on this machine's cores)",
    )
    g.add_argument(
        "--workers",
        type=positive_int,
        default=None,
        help="most jobs at once (default: as many as the CPUs allow); 1: no Ray, one after the "
        "other here",
    )
    g.add_argument("--no-ray", action="store_true", help="the same as --workers 1")
    g.add_argument(
        "--cpus-per-job",
        type=float,
        default=cpus_default,
        help=f"CPUs each job reserves; its thread count follows (default {every})",
    )
    g.add_argument(
        "--gpus-per-job",
        type=float,
        default=None,
        help="GPUs each training job reserves where the cluster has any (default: 1 for GPU work, "
        "else 0)",
    )
    g.add_argument(
        "--max-retries",
        type=non_negative_int,
        default=2,
        help="further attempts of a failed job (default 2)",
    )
    g.add_argument(
        "--dry-run",
        action="store_true",
        help="print the jobs, their resources and estimates; run nothing",
    )


def batch_config(a: argparse.Namespace, log_dir: Path) -> BatchConfig:
    return BatchConfig(
        log_dir=Path(log_dir),
        address=a.ray_address,
        workers=1 if a.no_ray else a.workers,
        max_retries=a.max_retries,
    )


def cpus_per_job(a: argparse.Namespace) -> float:
    """The CPUs each job reserves (its thread count follows): ``--cpus-per-job``, else 1 where Ray
    runs jobs side by side and every core where they run one at a time (``--workers 1`` /
    ``--no-ray``), which a single thread would leave half idle."""
    if a.cpus_per_job is not None:
        return float(a.cpus_per_job)
    return 1.0 if uses_ray(a) else float(os.cpu_count() or 1)


def uses_ray(a: argparse.Namespace) -> bool:
    """Whether the command's jobs go through Ray (not ``--workers 1`` / ``--no-ray``)."""
    return not (a.no_ray or a.workers == 1)


def jobs_progress(total: int | None = None, desc: str = "jobs", quiet: bool = False):
    """A progress callback for :func:`pipeline.orchestrate.jobs.run_jobs` (tqdm over jobs; none
    drawn when ``quiet``) and its closer."""
    from tqdm import tqdm

    bar = tqdm(
        total=total, desc=desc, unit="job", dynamic_ncols=True, file=sys.stderr, disable=quiet
    )

    def on_event(event: str, name: str, c: dict) -> None:
        bar.total = c["total"]  # known to the caller only once the jobs are made
        if event != "submitted":
            bar.update(1)
        bar.set_postfix_str(
            f"done {c['done'] + c['up to date']} running {c['running']} failed "
            f"{c['failed'] + c['skipped']} | {event} {name}",
            refresh=True,
        )

    return on_event, bar.close


@contextlib.contextmanager
def jobs_bar(
    desc: str, total: int | None = None, quiet: bool = False
) -> Iterator[Callable[[str, str, dict], None]]:
    """:func:`jobs_progress` for the ``with`` block: yields its callback and closes the bar on
    leaving the block however it ends."""
    on_event, close = jobs_progress(total, desc, quiet)
    try:
        yield on_event
    finally:
        close()


def run_with_bar(jobs: list[Job], cfg: BatchConfig, desc: str, quiet: bool = False) -> BatchResult:
    with jobs_bar(desc, len(jobs), quiet) as on_event:
        return run_jobs(jobs, cfg, on_event)


def ray_hint(e: Exception) -> str:
    """What to add to a CLI's error message when Ray could not be started or joined."""
    return (
        " (--workers 1 or --no-ray runs without Ray)"
        if isinstance(e, BatchError) and "Ray" in str(e)
        else ""
    )


def _split(s: str) -> list[str]:
    return [x for x in s.replace(" ", ",").split(",") if x]
