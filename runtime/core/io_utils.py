"""Atomic writes and hashing: outputs appear whole or not at all."""

from __future__ import annotations

import contextlib
import errno
import hashlib
import json
import math
import os
import re
import shutil
import tempfile
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import IO, Any

from .errors import FormatError, OutputError

try:
    import fcntl
except ImportError:  # pragma: no cover  (Windows: no advisory locks, one writer assumed)
    fcntl = None  # type: ignore[assignment]

try:  # Python 3.11+
    import tomllib
except ModuleNotFoundError:  # pragma: no cover
    import tomli as tomllib  # type: ignore[no-redef]


#: errors of writing that the output's path, not the data, explains (disk full, read-only, denied)
WRITE_ERRNOS = frozenset({errno.ENOSPC, errno.EDQUOT, errno.EROFS, errno.EACCES, errno.EPERM, errno.EFBIG})


class WriteError(OutputError, OSError):
    """An output that could not be written (disk full, read-only, denied): names the output.

    Both a NightlocError (one-line CLI error) and an OSError with the original ``errno``.
    """

    def __init__(self, path: str | os.PathLike, err: int, strerror: str) -> None:
        OSError.__init__(self, err, strerror)
        self.path = Path(path)
        self.message = f"{path}: cannot write ({strerror}); nothing was left half-written"

    def __str__(self) -> str:
        return self.message


def _write_error(path: Path, e: BaseException, inside: Path | None = None) -> WriteError | None:
    """``e`` as a WriteError naming ``path`` when it is a disk-full / read-only / denied error
    about ``path`` itself or something inside ``inside`` (a temporary); None for other errors."""
    if not isinstance(e, OSError) or e.errno not in WRITE_ERRNOS:
        return None
    if isinstance(e, WriteError):
        if inside is not None and inside in e.path.parents:  # a file of a temporary folder
            return WriteError(path / e.path.relative_to(inside), e.errno, e.strerror or "")
        return None
    about = e.filename
    if about is not None and inside is not None:
        about_path = Path(os.fsdecode(about))
        if about_path != inside and inside not in about_path.parents:
            return None  # e.g. an input that could not be read
    return WriteError(path, e.errno, e.strerror or os.strerror(e.errno))


def _umask() -> int:
    """The process umask (read by setting and restoring it)."""
    mask = os.umask(0)
    os.umask(mask)
    return mask


def _tmp_prefix(path: Path) -> str:
    """Prefix of this process's temporaries of ``path``: ``.<name>.pid<pid>.``."""
    return f".{path.name}.pid{os.getpid()}."


def _alive(pid: int) -> bool:
    """Whether a process with this id runs (on this machine); unknown counts as alive."""
    if pid == os.getpid() or os.name == "nt":
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except OSError:
        return True
    return True


def clean_stale_temps(path: str | os.PathLike) -> list[Path]:
    """Remove temporaries of ``path`` left by writers that no longer run (killed, crashed).

    Only ``.<name>.pid<pid>.*.tmp`` siblings whose process is gone are removed, so a
    concurrent writer of the same output keeps its temporary.
    """
    path = Path(path)
    start = f".{path.name}.pid"
    pattern = re.compile(rf"^{re.escape(start)}(\d+)\.[^/]*\.tmp$")
    removed: list[Path] = []
    try:
        entries = [e for e in os.scandir(path.parent) if e.name.startswith(start)]
    except (FileNotFoundError, NotADirectoryError):
        return removed
    for e in entries:
        m = pattern.match(e.name)
        if m is None or _alive(int(m.group(1))):
            continue
        _remove(Path(e.path))
        removed.append(Path(e.path))
    return removed


def _remove(path: Path) -> None:
    """Delete a file, link or directory tree; a missing path is fine."""
    if path.is_dir() and not path.is_symlink():
        shutil.rmtree(path, ignore_errors=True)
    else:
        with contextlib.suppress(FileNotFoundError):
            path.unlink()


@contextlib.contextmanager
def atomic_open(path: str | os.PathLike, mode: str = "w", **kwargs: Any) -> Iterator[IO]:
    """Open a temporary file beside ``path``; rename it over ``path`` only on success.

    Temporaries of ``path`` left behind by a killed writer are removed first.
    A disk-full, read-only or permission error is a :class:`WriteError` naming ``path``.
    """
    path = Path(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        clean_stale_temps(path)
        fd, tmp = tempfile.mkstemp(prefix=_tmp_prefix(path), suffix=".tmp", dir=path.parent)
    except OSError as e:
        raise (_write_error(path, e) or e) from None
    os.close(fd)
    try:
        os.chmod(tmp, 0o666 & ~_umask())  # mkstemp makes 0600; outputs follow the umask
        with open(tmp, mode, **kwargs) as f:
            yield f
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException as e:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        werr = _write_error(path, e, Path(tmp))
        if werr is not None:
            raise werr from None
        raise


def write_text_atomic(path: str | os.PathLike, text: str) -> None:
    """Write ``text`` to ``path`` atomically."""
    with atomic_open(path, "w", encoding="utf-8") as f:
        f.write(text)


def json_finite(obj: Any) -> Any:
    """``obj`` with every non-finite float (inf, -inf, NaN) replaced by None, for strict JSON."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: json_finite(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [json_finite(v) for v in obj]
    return obj


def write_json_atomic(path: str | os.PathLike, obj: Any, strict: bool = False) -> None:
    """Write ``obj`` as indented JSON to ``path`` atomically; ``strict``: standard JSON, every
    non-finite number written as ``null`` (:func:`json_finite`; Python otherwise writes
    ``Infinity`` / ``NaN``, which strict parsers reject)."""
    if strict:
        text = json.dumps(json_finite(obj), indent=2, sort_keys=False, allow_nan=False)
    else:
        text = json.dumps(obj, indent=2, sort_keys=False)
    write_text_atomic(path, text + "\n")


@contextlib.contextmanager
def atomic_dir(path: str | os.PathLike, overwrite: bool = False) -> Iterator[Path]:
    """Build a directory in a temporary sibling, then rename it to ``path`` on success.

    With ``overwrite`` an existing ``path`` is replaced only once the new one is complete.
    An existing file at ``path`` is refused (FileExistsError), before any work.
    A disk-full, read-only or permission error while writing it is a :class:`WriteError`
    naming ``path`` (or the file of it that could not be written).
    """
    path = Path(path)
    if path.exists() and not overwrite:
        raise FileExistsError(f"{path}: already exists (use --overwrite to replace it)")
    if path.exists() and not path.is_dir():
        raise FileExistsError(f"{path}: exists and is a file, not a folder (remove it or choose another)")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        clean_stale_temps(path)
        _remove(path.with_name(f".{path.name}.old"))  # left by the swap of earlier versions
        tmp = Path(tempfile.mkdtemp(prefix=_tmp_prefix(path), suffix=".tmp", dir=path.parent))
    except OSError as e:
        raise (_write_error(path, e) or e) from None
    os.chmod(tmp, 0o777 & ~_umask())  # mkdtemp makes 0700
    try:
        yield tmp
        _swap_in(tmp, path)
    except BaseException as e:
        shutil.rmtree(tmp, ignore_errors=True)
        werr = _write_error(path, e, tmp)
        if werr is not None:
            raise werr from None
        raise


def _swap_in(tmp: Path, path: Path) -> None:
    """Rename the finished ``tmp`` to ``path``, replacing an existing ``path`` last."""
    if not path.exists():
        os.replace(tmp, path)
        return
    old = path.with_name(f"{_tmp_prefix(path)}old.tmp")
    _remove(old)
    os.replace(path, old)
    try:
        os.replace(tmp, path)
    except BaseException:
        os.replace(old, path)
        raise
    _remove(old)


def _stamp(path: Path) -> tuple[int, int] | None:
    """(inode, mtime_ns) of ``path`` itself, None when it does not exist."""
    try:
        st = os.lstat(path)
    except OSError:
        return None
    return st.st_ino, st.st_mtime_ns


def _missing_parents(path: Path) -> list[Path]:
    """The ancestors of ``path`` that do not exist yet (a writer of ``path`` creates them)."""
    out = []
    for a in path.absolute().parents:
        if a.exists():
            break
        out.append(a)
    return out


@contextlib.contextmanager
def outputs_or_none(paths: Iterable[str | os.PathLike | None]) -> Iterator[None]:
    """Remove the ``paths`` (files or folders; None entries ignored) that the block wrote when
    it fails, so that a failed command leaves none of its outputs behind, complete or empty
    (nor one that blocks its rerun), and the folders made for them once empty; untouched
    paths stay."""
    ps = [Path(p) for p in paths if p is not None]
    before = {p: _stamp(p) for p in ps}
    made = sorted({a for p in ps for a in _missing_parents(p)}, key=lambda a: -len(a.parts))
    try:
        yield
    except BaseException:
        for p in ps:
            if _stamp(p) is not None and _stamp(p) != before[p]:
                _remove(p)
        for a in made:  # innermost first; a folder that holds anything else stays
            with contextlib.suppress(OSError):
                a.rmdir()
        raise


@contextlib.contextmanager
def exclusive_lock(path: str | os.PathLike, what: str) -> Iterator[None]:
    """Hold an exclusive advisory lock (``flock``) on the file ``path`` while the block runs.

    The file is created holding this process's id and removed at the end. When another
    process holds it, an :class:`~nightloc.runtime.core.errors.OutputError` says
    "``what`` is being written by process P" at once (nothing waits). A lock left by a killed
    process is free again (the kernel drops it with the process).
    """
    if fcntl is None:  # pragma: no cover
        yield
        return
    path = Path(path)
    while True:
        try:
            fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o666 & ~_umask())
        except OSError as e:
            raise (_write_error(path, e) or e) from None
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.pread(fd, 32, 0).decode("ascii", "replace").strip()
            os.close(fd)
            who = f"process {holder}" if holder.isdigit() else "another process"
            raise OutputError(
                f"{what} is being written by {who} (lock {path}); wait for it to finish or stop it"
            ) from None
        try:  # the previous holder may have removed the file between our open and flock
            same = os.stat(path).st_ino == os.fstat(fd).st_ino
        except FileNotFoundError:
            same = False
        if same:
            break
        os.close(fd)
    try:
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()}\n".encode("ascii"), 0)
        yield
    finally:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(path)
        os.close(fd)


def sha256_file(path: str | os.PathLike, chunk: int = 1 << 20) -> str:
    """Hex sha256 of a file, read in chunks."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(chunk):
            h.update(block)
    return h.hexdigest()


def check_stored_size(
    path: Path, expected: int, what: str, missing: str, says: str = "index.json says"
) -> int:
    """The size of a file that index.json describes: FormatError naming it when it is missing
    (``missing``) or not ``expected`` bytes ("corrupt or truncated <what>")."""
    if not path.is_file():
        raise FormatError(path, missing)
    size = path.stat().st_size
    if size != expected:
        raise FormatError(path, f"corrupt or truncated {what}: {size} bytes, {says} {expected}")
    return size


def check_stored_sha256(path: Path, expected: str | None, what: str, record: str = "index.json") -> None:
    """FormatError naming the file when its sha256 is not the one ``record`` holds ("corrupt <what>")."""
    if sha256_file(path) != expected:
        raise FormatError(path, f"corrupt {what}: sha256 does not match {record}")


def read_json(path: str | os.PathLike, missing: str = "file not found") -> Any:
    """Parse a JSON file; a missing or malformed file is a FormatError naming it (and the line)."""
    path = Path(path)
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise FormatError(path, missing) from None
    except json.JSONDecodeError as e:
        raise FormatError(path, f"not valid JSON ({e.msg})", e.lineno) from None


def read_toml(path: str | os.PathLike, missing: str = "file not found") -> dict[str, Any]:
    """Parse a TOML file; a missing or malformed file is a FormatError naming it."""
    path = Path(path)
    try:
        return tomllib.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise FormatError(path, missing) from None
    except tomllib.TOMLDecodeError as e:
        raise FormatError(path, f"not valid TOML ({e})") from None
