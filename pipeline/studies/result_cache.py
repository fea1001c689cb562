"""Results kept beside a study's runs, keyed by the fingerprint of what produced them.

A finished unit of work (an ablation row, a tradeoff configuration) writes ``{"key", "result"}``;
a rerun reuses the result only when its key (config, dataset fingerprint, test count, ...) is the
same, so an interrupted study resumes where it stopped and a changed input retrains.
"""

from __future__ import annotations

from pathlib import Path

from pipeline.core.fsutil import read_json_or, write_json_atomic


def dataset_fingerprint(data: Path) -> str:
    """A dataset's synth fingerprint (its meta.json), or its path where it has none."""
    return (read_json_or(Path(data) / "meta.json") or {}).get("fingerprint", str(data))


def kept_result(path: Path, key: str) -> dict | None:
    """The result kept at ``path`` when it was produced under ``key``; None otherwise (missing,
    damaged, or produced by something else)."""
    kept = read_json_or(path)
    if not isinstance(kept, dict) or kept.get("key") != key:
        return None
    return kept.get("result")


def keep_result(path: Path, key: str, result: dict) -> None:
    """Keep ``result`` at ``path`` under ``key`` (atomically)."""
    write_json_atomic(path, {"key": key, "result": result})
