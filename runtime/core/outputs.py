"""Output paths checked before any work: outputs never destroy inputs, nor replace silently.

Every command that writes calls :func:`check_outputs` first, so a bad output path (an input,
a folder where a file goes, an existing output without ``--overwrite``, a parent that is not
a writable folder) is a one-line error before a single image is decoded.
"""

from __future__ import annotations

import os
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

from .errors import OutputError

#: (label, path) of one input, e.g. ``("--index", Path("idx"))``
Input = tuple[str, str | os.PathLike]


@dataclass(frozen=True)
class Output:
    """One path a command will write.

    ``flag`` names the option in messages; ``is_dir`` for a folder output; ``marker`` is a
    file that an existing folder must hold to be replaced (so ``--overwrite`` never wipes a
    folder that is not this command's output); ``reusable`` outputs (a resumable work folder)
    may exist without ``--overwrite``.
    """

    path: Path
    flag: str
    is_dir: bool = False
    marker: str | None = None
    reusable: bool = False


def _resolve(p: str | os.PathLike) -> Path:
    """Absolute path with symlinks (and ``..`` after them) followed; missing tails kept, and a
    looping link kept as it is (``Path.resolve`` raises on one; reading it is what fails)."""
    return Path(os.path.realpath(p))


def _overlap(out: Path, inp: Path) -> str | None:
    """How an output path relates to an input path, or None when they are apart."""
    if out == inp:
        return "is"
    if inp in out.parents:
        return "lies inside"
    if out in inp.parents:
        return "contains"
    return None


def _check_apart(o: Output, resolved: Path, others: Sequence[tuple[str, Path, Path]], what: str) -> None:
    for label, raw, other in others:
        how = _overlap(resolved, other)
        if how is not None:
            raise OutputError(
                f"{o.path} ({o.flag}) {how} the {what} {raw} ({label}): outputs never overwrite or go "
                f"into inputs or other outputs; choose another path"
            )


def _check_kind(o: Output, overwrite: bool) -> None:
    p = o.path
    if not (p.exists() or p.is_symlink()):
        return
    if o.is_dir and not p.is_dir():
        raise OutputError(f"{p} ({o.flag}): exists and is a file, not a folder; remove it or choose another")
    if not o.is_dir and p.is_dir():
        raise OutputError(f"{p} ({o.flag}): is a folder; give a file path")
    if o.reusable:
        return
    if not overwrite:
        raise OutputError(f"{p} ({o.flag}): already exists (pass --overwrite to replace it)")
    if o.is_dir and o.marker and any(p.iterdir()) and not (p / o.marker).is_file():
        raise OutputError(
            f"{p} ({o.flag}): exists and is not an output of this command (no {o.marker}); "
            "refusing to replace it, even with --overwrite"
        )


def _check_parent(o: Output) -> None:
    """The nearest existing ancestor must be a writable folder (missing folders are created)."""
    anc = _resolve(o.path).parent
    while not anc.exists() and anc != anc.parent:
        anc = anc.parent
    if not anc.is_dir():
        raise OutputError(f"{o.path} ({o.flag}): cannot be created: {anc} is not a folder")
    if not os.access(anc, os.W_OK | os.X_OK):
        raise OutputError(f"{o.path} ({o.flag}): cannot be created: {anc} is not writable")


def check_outputs(outputs: Sequence[Output], inputs: Iterable[Input], overwrite: bool) -> None:
    """Refuse, before any work, outputs that would destroy an input or cannot be written.

    * an output that is, lies inside or contains an input (paths resolved, symlinks
      followed), or that overlaps another output;
    * a folder where a file goes or a file where a folder goes;
    * an existing output without ``overwrite`` (the message names the path and ``--overwrite``);
    * a parent that is not a writable folder.
    """
    ins = [(label, Path(p), _resolve(p)) for label, p in inputs]
    seen: list[tuple[str, Path, Path]] = []
    for o in outputs:
        resolved = _resolve(o.path)
        _check_apart(o, resolved, ins, "input")
        _check_apart(o, resolved, seen, "output")
        _check_kind(o, overwrite)
        _check_parent(o)
        seen.append((o.flag, o.path, resolved))
