"""What made a pipeline step's output: its fingerprint, kept in ``step.json`` in that output.

A step (of ``nerflab run``, ``make pipeline`` or a batch) is one nerflab command that reads inputs
and writes one directory. Its fingerprint is a digest of

* its command line (without ``--resume`` and ``--force``, which say how to get there, not what),
* the content of the user's inputs it reads (a file: its sha256; a folder: every file's relative
  name, size and modification time, hidden files aside),
* the step before it: that step's fingerprint and the size and time of the files it hands on (a
  training run's final.pt, which a resume replaces).

:func:`write_record` stores it after the step succeeded; a step is up to date when its output is
complete and :func:`read_record` gives today's fingerprint back. :func:`differences` says, in words,
what changed between two records.
"""

from __future__ import annotations

import os
from pathlib import Path

from pipeline.core.fsutil import fingerprint, read_json_or, sha256_file, write_json_atomic

RECORD = "step.json"  # in the step's output directory
HOW_NOT_WHAT = ("--resume", "--force")  # command-line words left out of the fingerprint


def file_stamp(path: Path) -> list[int] | None:
    """``[size, mtime_ns]`` of a file, None when it does not exist."""
    try:
        st = Path(path).stat()
    except OSError:
        return None
    return [st.st_size, st.st_mtime_ns]


def folder_identity(folder: Path) -> str:
    """A digest of every file below ``folder``: relative name, size, mtime (hidden names, which
    are temporaries and locks, and ``step.json`` left out)."""
    rows = []
    for root, dirs, files in os.walk(folder):
        dirs[:] = sorted(d for d in dirs if not d.startswith("."))
        for name in sorted(files):
            if name.startswith(".") or name == RECORD:
                continue
            p = Path(root, name)
            rows.append([str(p.relative_to(folder)), file_stamp(p)])
    return f"files:{len(rows)}:{fingerprint(rows)}"


def input_identity(path: Path) -> str:
    """The content identity of one input: ``sha256:...`` of a file, ``files:N:...`` of a folder
    (:func:`folder_identity`), ``missing`` when there is nothing at ``path``."""
    path = Path(path)
    if path.is_file():
        return f"sha256:{sha256_file(path)}"
    if path.is_dir():
        return folder_identity(path)
    return "missing"


def step_record(
    name: str, args: list[str], inputs: tuple[Path, ...], upstream: dict | None
) -> dict:
    """The record of step ``name`` run as ``args`` on ``inputs`` after the step ``upstream``
    (``{"step", "fingerprint", "files"}`` of the step before it, or None for the first).

    Returns ``{"step", "args", "inputs": {path: identity}, "upstream", "fingerprint"}``.
    """
    what = {
        "step": name,
        "args": [a for a in args if a not in HOW_NOT_WHAT],
        "inputs": {str(p): input_identity(p) for p in inputs},
        "upstream": upstream,
    }
    return {**what, "fingerprint": fingerprint(what)}


def upstream_of(name: str, record: dict | None, files: tuple[Path, ...]) -> dict:
    """What a step hands on to the next: its name, fingerprint and the stamps of ``files``."""
    return {
        "step": name,
        "fingerprint": (record or {}).get("fingerprint"),
        "files": {str(p): file_stamp(p) for p in files},
    }


def read_record(out: Path) -> dict | None:
    """The record in ``out`` (None when there is none, or it is not a JSON object)."""
    rec = read_json_or(Path(out) / RECORD)
    return rec if isinstance(rec, dict) and "fingerprint" in rec else None


def write_record(out: Path, record: dict) -> None:
    write_json_atomic(Path(out) / RECORD, record)


def _options(args: list[str]) -> dict[str, str]:
    """``{"--res": "64", "arg 1": "data", ...}`` of a command line (a flag without a value maps
    to "")."""
    out, i, n = {}, 0, 0
    while i < len(args):
        a = args[i]
        if a.startswith("-"):
            takes = i + 1 < len(args) and not args[i + 1].startswith("-")
            out[a] = args[i + 1] if takes else ""
            i += 2 if takes else 1
        else:
            out[f"arg {n}"] = a
            n, i = n + 1, i + 1
    return out


def differences(old: dict, new: dict) -> list[str]:
    """What differs between the record ``old`` (on disk) and ``new`` (asked for), in words:
    ``"--res 64 (was 32)"``, ``"input X changed"``, ``"the pose step before it changed"``."""
    out = []
    o, n = _options(old.get("args") or []), _options(new.get("args") or [])
    for k in sorted(set(o) | set(n), key=lambda k: (k.startswith("arg "), k)):
        if o.get(k) != n.get(k):
            out.append(f"{_word(k, n)} (was {_word(k, o)})")
    oi, ni = old.get("inputs") or {}, new.get("inputs") or {}
    for p in sorted(set(oi) | set(ni)):
        if p not in oi or p not in ni:
            out.append(f"input {p} {'added' if p in ni else 'no longer read'}")
        elif oi[p] != ni[p]:
            out.append(f"input {p} changed ({_short(ni[p])}, was {_short(oi[p])})")
    ou, nu = old.get("upstream") or {}, new.get("upstream") or {}
    if ou != nu:
        out.append(f"the {nu.get('step') or ou.get('step')} step before it was redone or changed")
    return out or ["the recorded fingerprint differs"]


def _word(key: str, options: dict[str, str]) -> str:
    """``--res 64``, ``--no-videos``, ``no --iters`` or ``arg 1 data`` of one option."""
    if key not in options:
        return f"no {key}"
    return f"{key} {options[key]}".rstrip()


def _short(identity: str) -> str:
    kind, _, rest = identity.partition(":")
    return f"{kind} {rest[:12]}" if rest else kind
