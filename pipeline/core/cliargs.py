"""argparse types shared by every stage's CLI: counts and amounts that refuse impossible values;
and the progress bar of a long CLI call.

argparse names the flag in its error (``argument --iters: must be a positive integer (1 or more), got 0``).
"""

from __future__ import annotations

import argparse
import contextlib
from collections.abc import Callable, Iterator


@contextlib.contextmanager
def progress_bar(quiet: bool, desc: str, unit: str, total: int | None = None) -> Iterator[Callable[[int, int], None]]:
    """A tqdm bar (none when ``quiet``) for the ``with`` block, closed on leaving it however it ends; yields
    the ``progress(done, total)`` callback the stages' long calls take (one call per finished item)."""
    from tqdm import tqdm

    bar = None if quiet else tqdm(total=total, desc=desc, unit=unit)

    def progress(done: int, n: int) -> None:
        if bar is not None:
            bar.total = n
            bar.update(1)

    try:
        yield progress
    finally:
        if bar is not None:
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
