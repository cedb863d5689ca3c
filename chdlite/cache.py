"""Where chdlite keeps generated data and measured references, and how it names them."""
from __future__ import annotations

import dataclasses
import errno
import hashlib
import json
import math
import os
import sys
import tempfile
from contextlib import contextmanager
from pathlib import Path

import numpy as np


def cache_dir() -> Path:
    """The cache folder (created if missing).

    ``$CHDLITE_CACHE`` if set; else ``<repo root>/.cache`` when the package sits in a source
    checkout (a ``pyproject.toml`` beside the ``chdlite`` folder); else ``~/.cache/chdlite``.
    """
    env = os.environ.get("CHDLITE_CACHE")
    if env is not None:
        if not env.strip():
            raise ValueError("CHDLITE_CACHE is set but empty; unset it or give a folder path")
        path = Path(env).expanduser()
    else:
        root = Path(__file__).resolve().parent.parent
        path = root / ".cache" if (root / "pyproject.toml").is_file() else Path.home() / ".cache" / "chdlite"
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise OSError(f"cannot create the chdlite cache folder {path}: {e}") from e
    return path


def plain(obj, strict: bool = True):
    """``obj`` as plain JSON data: dataclasses to dicts, tuples and arrays to lists, numpy scalars
    to Python numbers.

    ``strict`` (for hashing, :func:`config_hash`): a dataclass also records its type name, keys
    must be strings, a float that is a whole number becomes an int (1 and 1.0 must hash alike),
    and a non-finite float or an unknown type raises TypeError. Lenient (for results files): keys
    become strings, a non-finite float becomes None (strict JSON has no NaN), an unknown object
    its ``repr``."""
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        head = {"__dataclass__": type(obj).__name__} if strict else {}
        return {**head, **{f.name: plain(getattr(obj, f.name), strict) for f in dataclasses.fields(obj)}}
    if isinstance(obj, dict):
        if strict:
            bad = [k for k in obj if not isinstance(k, str)]
            if bad:
                raise TypeError(f"config_hash needs string keys, got key {bad[0]!r} ({type(bad[0]).__name__})")
        return {str(k): plain(v, strict) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [plain(v, strict) for v in obj]
    if isinstance(obj, np.ndarray):
        return plain(obj.tolist(), strict)
    if isinstance(obj, (bool, np.bool_)):
        return bool(obj)
    if isinstance(obj, (int, np.integer)):
        return int(obj)
    if isinstance(obj, (float, np.floating)):
        f = float(obj)
        if not math.isfinite(f):
            if strict:
                raise TypeError(f"config_hash cannot hash the non-finite float {f}")
            return None
        return int(f) if strict and f.is_integer() else f
    if obj is None or isinstance(obj, str):
        return obj
    if strict:
        raise TypeError(f"config_hash cannot hash a {type(obj).__name__} ({obj!r}); use dataclasses, "
                        f"dicts, lists, numbers, strings or None")
    return repr(obj)


def config_hash(obj) -> str:
    """First 16 hex characters of the sha256 of a canonical JSON of a dataclass or dict."""
    if not (isinstance(obj, dict) or (dataclasses.is_dataclass(obj) and not isinstance(obj, type))):
        raise TypeError(f"config_hash expects a dataclass instance or a dict, got {type(obj).__name__}")
    text = json.dumps(plain(obj), sort_keys=True, separators=(",", ":"), ensure_ascii=True)
    return hashlib.sha256(text.encode("utf-8")).hexdigest()[:16]


# the process's umask, read once at import (reading it means setting it, which is not thread-safe)
_UMASK = os.umask(0)
os.umask(_UMASK)


@contextmanager
def locked(path):
    """Hold an exclusive lock tied to ``path`` for the block, waiting while another process holds it.

    The lock is ``<path without suffix>.lock`` beside it (created if missing, never deleted: a
    file removed while a process waits on it would let a third take a lock of its own). Two
    kernels that need the same uncached model (two chapters open side by side, or notebooks run
    in parallel) then train it once: the second waits, and finds the first one's checkpoint.
    POSIX ``flock`` or Windows ``msvcrt.locking``; where neither exists, or the file system
    refuses locks, the block runs unlocked, which costs duplicated work and nothing else (every
    cache write is atomic, see :func:`atomic_write`)."""
    lock_path = Path(path).with_suffix(".lock")
    lock_path.parent.mkdir(parents=True, exist_ok=True)
    with open(lock_path, "a+b") as f:
        unlock = _acquire(f, lock_path)
        try:
            yield
        finally:
            if unlock is not None:
                unlock()


def _acquire(f, lock_path: Path):
    """Lock the open file ``f`` exclusively (waiting for it); the function that unlocks it, or
    None where no lock could be taken."""
    try:
        import fcntl
    except ImportError:
        fcntl = None
    if fcntl is not None:
        try:
            fcntl.flock(f.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            # a silent wait of minutes in a notebook looks like a hang: say what it waits for
            sys.stderr.write(f"waiting for another process that holds {lock_path}\n")
            sys.stderr.flush()
            fcntl.flock(f.fileno(), fcntl.LOCK_EX)
        except OSError:                     # a file system without locks (some network mounts)
            return None
        return lambda: fcntl.flock(f.fileno(), fcntl.LOCK_UN)
    try:
        import msvcrt
    except ImportError:
        return None
    f.seek(0)
    while True:
        try:
            msvcrt.locking(f.fileno(), msvcrt.LK_LOCK, 1)
            break
        except OSError as e:                # LK_LOCK gives up after ten one-second tries: try again
            if e.errno not in (errno.EDEADLOCK, errno.EACCES):
                return None

    def unlock():
        f.seek(0)
        msvcrt.locking(f.fileno(), msvcrt.LK_UNLCK, 1)
    return unlock


@contextmanager
def atomic_write(path, binary: bool = False):
    """Open a temporary file beside ``path`` for writing; on success it replaces ``path`` in one
    step (``os.replace``), on any error it is removed. A reader never sees a half-written file,
    even when another process writes the same cache entry at the same time. The file gets the
    mode a plain ``open`` would give it (an existing file keeps its own): the temporary file is
    created private (0600), and a results file must stay readable by others once committed."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    try:
        mode = path.stat().st_mode & 0o777
    except FileNotFoundError:
        mode = 0o666 & ~_UMASK
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.name + ".", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb" if binary else "w") as f:
            yield f
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, mode)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
