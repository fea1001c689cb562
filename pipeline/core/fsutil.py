"""Small file-system helpers shared by every stage: atomic writes, locks, fingerprints, versions.

A stage writes its outputs into a temporary sibling directory and renames it into place at the
end, so an interrupted run never leaves a directory that looks complete.

Temporary names carry the writer's pid and a tag of its host, so the leftovers of a process that
died (``kill -9``, out of memory, power loss) can be told from those of a live writer and are
removed at the next write of the same target:

    ``.NAME.tmp-PID-HOST-RAND/``   staging directory of :func:`atomic_directory`
    ``.NAME.old-PID-HOST-RAND/``   the previous ``NAME`` while it is being swapped out
    ``.NAME.PID-HOST.RAND.tmp``    temporary file of :func:`atomic_path`
    ``.NAME.lock``                 lock file of :func:`directory_lock` (removed on release)

``HOST`` is 8 hex digits of a hash of the host name: leftovers of another host (a shared file
system) are never touched, since whether their pid lives cannot be told from here. Names without
a pid are removed once nothing in them changed for :data:`STALE_UNOWNED_S` seconds (a day). A
``NAME`` too long to carry a suffix within :data:`NAME_MAX` is shortened (:func:`short_stem`).
Temporaries are made fresh (``O_EXCL``, ``mkdir``) and never reached through a symbolic link.
"""

from __future__ import annotations

import contextlib
import datetime
import errno
import fcntl
import hashlib
import json
import logging
import math
import os
import platform
import re
import shutil
import socket
import sys
import tempfile
import time
import uuid
from importlib import metadata
from pathlib import Path
from typing import Any, Iterator

from pipeline.core.errors import NerflabError

log = logging.getLogger(__name__)

STALE_UNOWNED_S = 24 * 3600  # age after which a temporary name without a pid is taken for dead
LOCK_SUFFIX = ".lock"
NAME_MAX = 255  # bytes of one file name (ext4, xfs, btrfs, tmpfs, NFS all allow 255)
# bytes a temporary name adds to NAME: ``.`` + ``.tmp-`` + a pid (10 digits) + ``-HOST-RAND``
TEMP_NAME_EXTRA = 34


class LockedError(NerflabError):
    """Another process holds the lock of a directory (it is writing there now)."""


class NotWritableError(NerflabError):
    """A directory (or the place it would be made in) cannot be written by this process."""


class DiskFullError(NotWritableError):
    """The file system ran out of space (or of this user's quota) while something was written."""


# OS errors a user fixes (free space, a shorter name), as the problem each one is
USER_OS_ERRORS = {
    errno.ENOSPC: "the disk is full",
    errno.EDQUOT: "the disk quota of this user is used up",
    errno.ENAMETOOLONG: "a file name is too long for the file system",
}


def _free_bytes(path: Path) -> str:
    """``12.3 MB free`` on the file system of ``path`` (or of its nearest existing parent)."""
    here = next((a for a in (path, *path.parents) if a.exists()), Path("/"))
    try:
        return f"{shutil.disk_usage(here).free / 1e6:.1f} MB free"
    except OSError:
        return "free space unknown"


def user_os_error(e: OSError, where: str | os.PathLike | None = None) -> NotWritableError | None:
    """:func:`user_os_error_message` as an error to raise: a :class:`DiskFullError` for a full
    disk or quota, a :class:`NotWritableError` for a name too long; None for any other error."""
    message = user_os_error_message(e, where)
    if message is None:
        return None
    return (NotWritableError if e.errno == errno.ENAMETOOLONG else DiskFullError)(message)


def user_os_error_message(e: OSError, where: str | os.PathLike | None = None) -> str | None:
    """What went wrong and what helps, for an OS error a user fixes (:data:`USER_OS_ERRORS`:
    a full disk, a used-up quota, a name too long); None for any other error (a bug).

    The message names the file (``e.filename``, else ``where``) and, for a full disk, the space
    left there: ``/data/run/ckpt.pt: the disk is full (No space left on device; 0.0 MB free):
    free space there or write elsewhere, then run again``.
    """
    problem = USER_OS_ERRORS.get(e.errno)
    if problem is None:
        return None
    name = e.filename if e.filename is not None else where
    path = Path(os.fsdecode(name)) if name is not None else None
    at = f"{path}: " if path is not None else ""
    if e.errno == errno.ENAMETOOLONG:
        size = len(os.fsencode(path.name)) if path is not None else "?"
        return (
            f"{at}{problem} ({e.strerror}; the last name has {size} bytes, most file systems allow "
            f"{NAME_MAX}): choose a shorter name"
        )
    free = f"; {_free_bytes(path)}" if path is not None else ""
    return (
        f"{at}{problem} ({e.strerror}{free}): free space there or write elsewhere, then run again"
    )


# --- who writes: pids, hosts and leftovers of dead processes --------------------------------------


def host_tag(host: str | None = None) -> str:
    """8 hex digits naming a host in temporary names (``host`` default: this one)."""
    return hashlib.sha256((host or socket.gethostname()).encode()).hexdigest()[:8]


def pid_alive(pid: int) -> bool:
    """True when a process ``pid`` exists on this host (also when it belongs to another user)."""
    if pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _owner_tag() -> str:
    return f"{os.getpid()}-{host_tag()}"


def short_stem(name: str, extra: int = TEMP_NAME_EXTRA) -> str:
    """``name`` as the temporaries and the lock of a file ``name`` carry it: ``name`` itself when
    ``extra`` more bytes still fit in :data:`NAME_MAX`, otherwise its first bytes, ``~`` and 8 hex
    digits of its hash (distinct names keep distinct stems).

        >>> short_stem("out")
        'out'
        >>> len(short_stem("x" * 240).encode()) + TEMP_NAME_EXTRA <= NAME_MAX
        True
    """
    raw = name.encode(errors="surrogateescape")
    if len(raw) + extra <= NAME_MAX:
        return name
    head = raw[: NAME_MAX - extra - 9].decode(errors="ignore")
    return f"{head}~{hashlib.sha256(raw).hexdigest()[:8]}"


def _newest_mtime(path: Path) -> float:
    """The latest modification time of ``path`` and everything below it."""
    newest = path.lstat().st_mtime
    if path.is_dir() and not path.is_symlink():
        for root, dirs, files in os.walk(path):
            for n in dirs + files:
                with contextlib.suppress(OSError):
                    newest = max(newest, os.lstat(os.path.join(root, n)).st_mtime)
    return newest


def is_dead_leftover(
    pid: int | None, tag: str | None, path: Path, now: float | None = None
) -> bool:
    """Whether a temporary ``path`` named with ``pid`` and host ``tag`` (None: an old name) is
    garbage.

    Ours (this host) and its pid gone: yes. Another host's: no (its pid cannot be checked here).
    No pid in the name: when nothing in it changed for :data:`STALE_UNOWNED_S` seconds.
    """
    if pid is not None:
        return tag == host_tag() and not pid_alive(pid)
    try:
        return (now if now is not None else time.time()) - _newest_mtime(path) > STALE_UNOWNED_S
    except OSError:
        return False


def _remove(path: Path) -> None:
    if path.is_dir() and not path.is_symlink():
        shutil.rmtree(path, ignore_errors=True)
    else:
        with contextlib.suppress(FileNotFoundError):
            path.unlink()


def remove_dead_leftovers(target: str | os.PathLike) -> list[Path]:
    """Remove the temporaries of ``target`` left by dead writers (see the module docstring); the
    paths removed.

    One is put back instead: a writer killed between its two renames in :func:`atomic_directory`
    leaves no ``target`` but its previous version as ``.NAME.old-*``, which becomes ``target``
    again.
    """
    target = Path(target)
    n = re.escape(short_stem(target.name))
    patterns = (
        re.compile(
            rf"^\.{n}\.(?P<kind>tmp|old)-(?:(?P<pid>\d+)-(?P<tag>[0-9a-f]{{8}})-)?[0-9a-f]{{8}}$"
        ),  # dirs
        re.compile(
            rf"^\.{n}\.(?:(?P<pid>\d+)-(?P<tag>[0-9a-f]{{8}})\.)?[a-z0-9_]{{8}}\.tmp$"
        ),  # files
    )
    removed = []
    try:
        entries = list(os.scandir(target.parent))
    except OSError:
        return removed
    now = time.time()
    for e in entries:
        m = next((m for p in patterns if (m := p.match(e.name))), None)
        if m is None:
            continue
        pid = int(m["pid"]) if m["pid"] else None
        path = Path(e.path)
        if not is_dead_leftover(pid, m["tag"], path, now):
            continue
        # only a real directory is put back: a planted link would become ``target``
        old = m.groupdict().get("kind") == "old" and e.is_dir(follow_symlinks=False)
        if old and not os.path.lexists(target):
            os.replace(path, target)
            log.warning(
                "%s: its writer died while swapping it for a new version; the previous version "
                "(%s) is put back",
                target,
                path.name,
            )
            continue
        _remove(path)
        removed.append(path)
    if removed:
        log.info(
            "%s: removed %d leftover(s) of writers that died: %s",
            target,
            len(removed),
            ", ".join(p.name for p in removed),
        )
    return removed


# --- atomic writes --------------------------------------------------------------------------------


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike) -> Iterator[Path]:
    """Yield a fresh temporary path beside ``path``; when the block succeeds it is renamed onto
    ``path``.

    The temporary name is unique per call (``.NAME.PID-HOST.XXXXXXXX.tmp``, ``NAME`` shortened by
    :func:`short_stem`), so two writers never share one, and the leftovers of dead writers are
    removed first (:func:`remove_dead_leftovers`); on an exception it is removed and ``path`` keeps
    its old content; the file gets the permissions a plain ``open`` would give (the umask's). It is
    made new (``O_EXCL | O_NOFOLLOW``: a link planted at its name is never followed), and a
    temporary that is a symbolic link when the block ends is refused (:class:`NotWritableError`),
    not renamed into place. Write it with any library that writes to exactly the path it is given
    (``torch.save(state, tmp)``; PIL with an explicit ``format=``, since the suffix is ``.tmp``; not
    ``np.save``, which appends ``.npy``)::

        with atomic_path(run_dir / "final.pt") as tmp:
            torch.save(state, tmp)
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    remove_dead_leftovers(path)
    fd, tmp = tempfile.mkstemp(  # O_CREAT | O_EXCL | O_NOFOLLOW, a fresh name on a clash
        prefix=f".{short_stem(path.name)}.{_owner_tag()}.", suffix=".tmp", dir=path.parent
    )
    try:
        os.fchmod(fd, 0o666 & ~_umask())  # mkstemp makes 0600 files; fchmod follows no name
    finally:
        os.close(fd)
    try:
        yield Path(tmp)
        refuse_symlink(Path(tmp), path)
        os.replace(tmp, path)
    finally:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)


def refuse_symlink(tmp: Path, final: Path) -> None:
    """A :class:`NotWritableError` when the temporary ``tmp`` of ``final`` is a symbolic link (it
    was replaced while being written: renamed into place it would make ``final`` a link)."""
    if tmp.is_symlink():
        raise NotWritableError(
            f"{final}: its temporary {tmp} was replaced by a symbolic link while it was being "
            "written; nothing was written through it and it is not renamed into place: find out "
            f"who writes in {final.parent}, then write again"
        )


def open_no_follow(path: Path, final: Path, flags: int = os.O_WRONLY | os.O_TRUNC) -> int:
    """``os.open(path, flags | O_NOFOLLOW)``; a link at ``path`` (the temporary of ``final``) is
    refused (:class:`NotWritableError`), never followed."""
    try:
        return os.open(path, flags | os.O_NOFOLLOW)
    except OSError:
        if path.is_symlink():
            refuse_symlink(path, final)
        raise


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def write_text_atomic(path: str | os.PathLike, text: str) -> None:
    """Write ``text`` to ``path`` through a temporary file and a rename (never half-written; the
    temporary is opened with ``O_NOFOLLOW``)."""
    with atomic_path(path) as tmp:
        with os.fdopen(open_no_follow(tmp, Path(path)), "w") as f:
            f.write(text)


def read_json_object(
    path: str | os.PathLike, error: type[Exception] = NerflabError, hint: str = ""
) -> dict:
    """The JSON object in ``path``; a missing, unreadable or damaged file raises ``error`` naming it
    (``hint``: what to do about a damaged one)."""
    path = Path(path)
    try:
        obj = json.loads(path.read_text())
    except OSError as e:
        raise error(f"{path}: cannot read: {e}") from e
    except ValueError as e:
        raise error(f"{path}: damaged (not valid JSON: {e}){'; ' + hint if hint else ''}") from e
    if not isinstance(obj, dict):
        raise error(f"{path}: damaged (a JSON object was expected, got {type(obj).__name__})")
    return obj


def read_json_or(path: str | os.PathLike, default: Any = None) -> Any:
    """The JSON in ``path``, or ``default`` where the file is missing, unreadable or not JSON (for
    optional files: a lineage record, a kept result)."""
    try:
        return json.loads(Path(path).read_text())
    except (OSError, ValueError):
        return default


def write_json_atomic(path: str | os.PathLike, obj: Any) -> None:
    """Write strict JSON to ``path`` through a temporary file and a rename (never half-written).

    Non-finite floats become ``null`` (see :func:`finite_json`); when ``obj`` is a dict, the key
    ``"non_finite"`` lists what they were (``["metrics.psnr: nan"]``), added to any list it holds.
    """
    clean, notes = finite_json(obj)
    if notes and isinstance(clean, dict):
        before = clean.get("non_finite")
        clean["non_finite"] = (before if isinstance(before, list) else []) + notes
    text = json.dumps(clean, indent=2, sort_keys=False, allow_nan=False, default=_json_default)
    write_text_atomic(path, text + "\n")


def finite_json(obj: Any, where: str = "") -> tuple[Any, list[str]]:
    """A copy of ``obj`` fit for strict JSON, and a note per non-finite float it replaced with None.

    Dicts, lists, tuples and numpy arrays are walked (arrays and tuples become lists); numpy
    scalars become Python ones; a NaN or infinite float becomes None with a note ``"PATH: VALUE"``,
    PATH in dots and brackets (``views[3].psnr``; ``$`` for ``obj`` itself). Anything else is kept
    as it is (``json.dumps`` decides about it).

        >>> finite_json({"a": [1.0, float("nan")], "b": {"c": float("-inf")}})
        ({'a': [1.0, None], 'b': {'c': None}}, ['a[1]: nan', 'b.c: -inf'])
    """
    import numpy as np

    if isinstance(obj, dict):
        out, notes = {}, []
        for k, v in obj.items():
            out[k], sub = finite_json(v, f"{where}.{k}" if where else str(k))
            notes += sub
        return out, notes
    if isinstance(obj, np.ndarray):
        obj = obj.tolist()
    if isinstance(obj, (list, tuple)):
        out, notes = [], []
        for i, v in enumerate(obj):
            item, sub = finite_json(v, f"{where}[{i}]")
            out.append(item)
            notes += sub
        return out, notes
    if isinstance(obj, np.generic):
        obj = obj.item()
    if isinstance(obj, float) and not math.isfinite(obj):
        return None, [f"{where or '$'}: {obj}"]
    return obj, []


def _json_default(o: Any):
    import numpy as np

    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, (np.floating, np.integer, np.bool_)):
        return o.item()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"cannot serialise {type(o).__name__} to JSON")


@contextlib.contextmanager
def atomic_directory(final: str | os.PathLike) -> Iterator[Path]:
    """Yield a fresh temporary directory next to ``final``; on success it replaces ``final``.

    On an exception the temporary directory is removed and ``final`` is left untouched. An existing
    ``final`` is swapped out only after the new one is complete. Staging directories of writers that
    died are removed first (:func:`remove_dead_leftovers`). Two live writers of one ``final`` do not
    see each other here (the last rename wins): hold :func:`directory_lock` around it to refuse the
    second one.

    The staging directory is made by ``mkdir`` of a fresh name (:func:`fresh_directory`), which
    never follows a link planted there; a staging directory that is a link when the block ends is
    refused (:class:`NotWritableError`), not renamed into place.
    """
    final = Path(final)
    final.parent.mkdir(parents=True, exist_ok=True)
    remove_dead_leftovers(final)
    tmp = fresh_directory(final, "tmp")
    try:
        yield tmp
        refuse_symlink(tmp, final)
    except BaseException:
        if tmp.is_symlink():
            tmp.unlink()  # the link only, at our own staging name; never what it points to
        else:
            shutil.rmtree(tmp, ignore_errors=True)
        raise
    old = None
    if final.exists():
        old = _fresh_name(final, "old")
        os.replace(final, old)
    os.replace(tmp, final)
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)


def _fresh_name(final: Path, kind: str) -> Path:
    """``.NAME.KIND-PID-HOST-RAND`` beside ``final`` that nothing (not even a link) holds now."""
    stem = short_stem(final.name)
    for _ in range(100):
        p = final.parent / f".{stem}.{kind}-{_owner_tag()}-{uuid.uuid4().hex[:8]}"
        if not os.path.lexists(p):
            return p
    raise NotWritableError(f"{final}: no free temporary name beside it in {final.parent}")


def fresh_directory(final: Path, kind: str = "tmp") -> Path:
    """A new, empty directory ``.NAME.KIND-PID-HOST-RAND`` beside ``final``, made by ``mkdir``
    (which fails on any name that exists, a link included, and then another name is drawn)."""
    for _ in range(100):
        p = _fresh_name(final, kind)
        try:
            p.mkdir()
        except FileExistsError:  # made between the check and the mkdir: draw again
            continue
        return p
    raise NotWritableError(f"{final}: no free staging name beside it in {final.parent}")


# --- directory locks ------------------------------------------------------------------------------


def lock_path(dir_path: str | os.PathLike) -> Path:
    """The lock file of a directory: the sibling ``PARENT/.NAME.lock``.

    A sibling rather than a file inside: the directory may not exist yet, and
    :func:`atomic_directory` replaces it by a rename, which would carry a lock file inside away.
    A name too long to take the suffix is shortened (:func:`short_stem`).
    """
    d = Path(dir_path)
    return d.parent / f".{short_stem(d.name, 1 + len(LOCK_SUFFIX))}{LOCK_SUFFIX}"


def lock_owner_record(what: str) -> dict:
    """What a lock file holds: this process's pid, host, start time and command line."""
    now = time.time()
    return {
        "pid": os.getpid(),
        "host": socket.gethostname(),
        "since": datetime.datetime.fromtimestamp(now).astimezone().isoformat(timespec="seconds"),
        "since_unix": now,
        "command": list(sys.argv),
        "what": what,
    }


def describe_owner(record: dict | None) -> str:
    """``pid 123 on host h since 2025-01-02T03:04:05+00:00 (python -m synth ...)`` of a lock
    record."""
    if not record:
        return "a process that has not written its name yet (it is starting)"
    cmd = " ".join(map(str, record.get("command") or [])) or "?"
    return (
        f"pid {record.get('pid')} on host {record.get('host')} since {record.get('since')} ({cmd})"
    )


def _read_record(fd: int) -> dict | None:
    try:
        raw = os.pread(fd, 1 << 16, 0)
        rec = json.loads(raw.decode()) if raw.strip() else None
    except (OSError, ValueError):
        return None
    return rec if isinstance(rec, dict) else None


def _open_locked(path: Path, dir_path: Path, what: str) -> int:
    """An fd of ``path`` holding its exclusive flock; the file at ``path`` is the one locked."""
    for _ in range(100):
        if path.is_symlink():
            raise NotWritableError(
                f"{dir_path}: its lock file {path} is a symbolic link; a lock is never written "
                "through one (it would overwrite the file it points to): remove the link"
            )
        try:
            # O_NOFOLLOW: a link made between the check and the open is refused too (ELOOP)
            fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_NOFOLLOW, 0o666)
        except OSError as e:
            raise NotWritableError(
                f"{dir_path}: cannot create its lock file {path} ({e.strerror}); "
                "choose a directory this user can write to"
            ) from e
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = _read_record(fd)
            os.close(fd)
            raise LockedError(
                f"{dir_path}: another process is writing this {what}: "
                f"{describe_owner(holder)}; wait for it to finish or stop it, "
                "or choose another directory"
            ) from None
        try:
            here, ours = os.stat(path), os.fstat(fd)
            same = (here.st_dev, here.st_ino) == (ours.st_dev, ours.st_ino)
        except FileNotFoundError:
            same = False
        if same:
            return fd
        os.close(
            fd
        )  # the holder released and removed the file between our open and our flock: again
    raise LockedError(
        f"{dir_path}: its lock file {path} keeps being replaced; another process is "
        f"taking this {what} over and over"
    )


def _note_takeover(previous: dict | None, dir_path: Path) -> None:
    if not previous or previous.get("pid") == os.getpid():
        return
    same_host = previous.get("host") == socket.gethostname()
    if same_host and isinstance(previous.get("pid"), int) and not pid_alive(previous["pid"]):
        log.warning(
            "%s: lock of %s was left by a process that is gone; taken over",
            dir_path,
            describe_owner(previous),
        )
    else:  # another host's, or its pid now names another process: the flock says it is free
        log.warning(
            "%s: lock file of %s was left behind (its flock is free); taken over",
            dir_path,
            describe_owner(previous),
        )


def make_parent_dir(dir_path: str | os.PathLike) -> Path:
    """Make the parent directory of ``dir_path`` (and its parents); it, or a
    :class:`NotWritableError`.

    The message names what is in the way: a file where a directory should be, or a directory this
    user cannot write to.
    """
    parent = Path(dir_path).parent
    existing = next((a for a in (parent, *parent.parents) if a.exists()), None)
    if existing is not None and not existing.is_dir():
        raise NotWritableError(
            f"{dir_path}: cannot be made, {existing} is a file, not a directory; "
            "choose another place"
        )
    try:
        parent.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise NotWritableError(
            f"{dir_path}: cannot create {parent} ({e.strerror}); "
            "choose a directory this user can write to"
        ) from e
    return parent


def refuse_output_over_inputs(out: str | os.PathLike, inputs: dict[str, str | os.PathLike]) -> None:
    """Refuse, before any work, an output that is one of ``inputs`` (label -> path), contains one or
    lies inside one: a stage replaces its output directory whole, which would destroy the input.
    Paths are compared resolved (symlinks followed, ``..`` folded).

    Raises:
        NotWritableError: naming the output and the input.
    """
    o = Path(out).resolve()
    for label, path in inputs.items():
        i = Path(path).resolve()
        if o == i:
            how = "is"
        elif o.is_relative_to(i):
            how = "lies inside"
        elif i.is_relative_to(o):
            how = "contains"
        else:
            continue
        raise NotWritableError(
            f"the output {out} {how} the input {label} {path}; writing it would replace the "
            "input: choose an output outside every input"
        )


def refuse_non_directory(dir_path: str | os.PathLike) -> Path:
    """``dir_path``, or a :class:`NotWritableError` when it exists and is not a directory.

    A stage calls it before it writes anything: :func:`atomic_directory` would otherwise rename the
    file out of the way, and a run directory would fail with a traceback at its first write.
    """
    p = Path(dir_path)
    if p.exists() and not p.is_dir():
        raise NotWritableError(
            f"{p}: exists and is not a directory; choose another place (or remove the file)"
        )
    return p


@contextlib.contextmanager
def directory_lock(dir_path: str | os.PathLike, what: str = "directory") -> Iterator[Path]:
    """Hold an exclusive lock on ``dir_path`` for the block; a second holder is refused at once.

    The lock is ``fcntl.flock(LOCK_EX | LOCK_NB)`` on :func:`lock_path` (``PARENT/.NAME.lock``,
    parents made as needed), which holds JSON of the owner (:func:`lock_owner_record`) and is
    removed on release. The kernel drops a flock when its process dies, however it dies, so the
    file of a killed owner is simply taken over (and a line logged). It is an advisory lock: it
    binds only writers that take it; within one process a second ``directory_lock`` of the same
    directory is refused too. (On NFS, Linux maps flock onto POSIX byte-range locks.)

    Args:
        dir_path: the directory to be written (it need not exist).
        what: what is written there, for the message (``"synth dataset"``).

    Yields:
        The lock file's path.

    Raises:
        LockedError: another process holds it; the message names the directory and the holder.
        NotWritableError: the lock file cannot be made (parent not writable, a file in the way).
    """
    dir_path = Path(dir_path)
    path = lock_path(dir_path)
    make_parent_dir(dir_path)
    fd = _open_locked(path, dir_path, what)
    try:
        _note_takeover(_read_record(fd), dir_path)
        os.ftruncate(fd, 0)
        os.pwrite(fd, (json.dumps(lock_owner_record(what)) + "\n").encode(), 0)
        yield path
    finally:
        with contextlib.suppress(FileNotFoundError):
            # while still holding the flock: a waiter that opened it retries (see _open_locked)
            path.unlink()
        os.close(fd)


def sha256_file(path: str | os.PathLike, chunk: int = 1 << 20) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(chunk):
            h.update(block)
    return h.hexdigest()


def fingerprint(obj: Any) -> str:
    """Stable short hash of a JSON-serialisable object (sorted keys)."""
    blob = json.dumps(obj, sort_keys=True, default=_json_default).encode()
    return hashlib.sha256(blob).hexdigest()[:16]


def package_versions(
    names: tuple[str, ...] = (
        "nerflab",
        "numpy",
        "mitsuba",
        "drjit",
        "torch",
        "pycolmap",
        "OpenEXR",
        "trimesh",
        "scikit-image",
    ),
) -> dict:
    out = {"python": platform.python_version()}
    for n in names:
        try:
            out[n] = metadata.version(n)
        except metadata.PackageNotFoundError:
            out[n] = None
    return out
