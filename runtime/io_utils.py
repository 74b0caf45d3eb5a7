"""Atomic writes and hashing: outputs appear whole or not at all."""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import re
import shutil
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import IO, Any

from .errors import FormatError

try:  # Python 3.11+
    import tomllib
except ModuleNotFoundError:  # pragma: no cover
    import tomli as tomllib  # type: ignore[no-redef]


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
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    clean_stale_temps(path)
    fd, tmp = tempfile.mkstemp(prefix=_tmp_prefix(path), suffix=".tmp", dir=path.parent)
    os.close(fd)
    try:
        os.chmod(tmp, 0o666 & ~_umask())  # mkstemp makes 0600; outputs follow the umask
        with open(tmp, mode, **kwargs) as f:
            yield f
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


def write_text_atomic(path: str | os.PathLike, text: str) -> None:
    """Write ``text`` to ``path`` atomically."""
    with atomic_open(path, "w", encoding="utf-8") as f:
        f.write(text)


def write_json_atomic(path: str | os.PathLike, obj: Any) -> None:
    """Write ``obj`` as indented JSON to ``path`` atomically."""
    write_text_atomic(path, json.dumps(obj, indent=2, sort_keys=False) + "\n")


@contextlib.contextmanager
def atomic_dir(path: str | os.PathLike, overwrite: bool = False) -> Iterator[Path]:
    """Build a directory in a temporary sibling, then rename it to ``path`` on success.

    With ``overwrite`` an existing ``path`` is replaced only once the new one is complete.
    An existing file at ``path`` is refused (FileExistsError), before any work.
    """
    path = Path(path)
    if path.exists() and not overwrite:
        raise FileExistsError(f"{path}: already exists (use --overwrite to replace it)")
    if path.exists() and not path.is_dir():
        raise FileExistsError(f"{path}: exists and is a file, not a folder (remove it or choose another)")
    path.parent.mkdir(parents=True, exist_ok=True)
    clean_stale_temps(path)
    _remove(path.with_name(f".{path.name}.old"))  # left by the swap of earlier versions
    tmp = Path(tempfile.mkdtemp(prefix=_tmp_prefix(path), suffix=".tmp", dir=path.parent))
    os.chmod(tmp, 0o777 & ~_umask())  # mkdtemp makes 0700
    try:
        yield tmp
        _swap_in(tmp, path)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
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
