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


def per_name(value_type: Callable[[str], float | int]) -> Callable[[str], float | int | dict[str, float | int]]:
    """An argparse type: one value for every item (``2``) or one per named item (``fast=2,balanced=3``), each
    checked by ``value_type``; read it with :func:`value_for`."""

    def parse(text: str) -> float | int | dict[str, float | int]:
        if "=" not in text:
            return value_type(text)
        out: dict[str, float | int] = {}
        for part in (p.strip() for p in text.split(",") if p.strip()):
            name, sep, v = part.partition("=")
            if not sep or not name.strip():
                raise argparse.ArgumentTypeError(f"expected NAME=VALUE pairs separated by commas, got {part!r}")
            try:
                out[name.strip()] = value_type(v.strip())
            except argparse.ArgumentTypeError as e:
                raise argparse.ArgumentTypeError(f"{name.strip()}: {e}") from None
        return out

    return parse


def value_for(value: float | int | dict[str, float | int] | None, name: str) -> float | int | None:
    """``value`` for ``name``: the single value, the named one, or None (unnamed: the default)."""
    return value.get(name) if isinstance(value, dict) else value
