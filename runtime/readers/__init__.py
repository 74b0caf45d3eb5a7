"""Dataset and format readers (torch-free).

:func:`open_dataset` is the one entry point; it recognises

* ``robotcar``: a RobotCar Seasons root (also the synthetic world): ``images/overcast-reference``
  or ``3D-models/all-merged/all.nvm`` (:mod:`.robotcar`);
* ``sped``: ``query/`` + ``ref/`` (+ ``ground_truth.csv``) (:mod:`.placeset`);
* ``folder``: a folder with ``poses.csv`` (:mod:`.folder`);
* ``nordland``: two or more condition folders sharing file names (:mod:`.placeset`);
* ``folder`` again: any other folder holding images (a plain folder, no poses).

Keyword options go to the chosen loader (see :func:`load_robotcar`, :func:`load_folder`,
:func:`load_nordland`, :func:`load_sped`).
"""

from __future__ import annotations

import inspect
import os
from collections.abc import Callable
from pathlib import Path
from typing import Any

from ..errors import FormatError
from ..images import IMAGE_SUFFIXES
from ..records import Dataset
from .folder import POSES_CSV, load_folder
from .nvm import NvmModel, read_nvm
from .placeset import is_nordland, is_sped, load_nordland, load_sped
from .robotcar import is_robotcar_root, load_robotcar

LOADERS: dict[str, Callable[..., Dataset]] = {
    "robotcar": load_robotcar,
    "folder": load_folder,
    "nordland": load_nordland,
    "sped": load_sped,
}
KINDS = ("auto", *LOADERS)
#: options that any caller may pass; kinds whose loader does not take them ignore them
GENERIC_OPTIONS = frozenset({"test_poses", "missing"})

__all__ = [
    "KINDS",
    "NvmModel",
    "detect_kind",
    "load_folder",
    "load_nordland",
    "load_robotcar",
    "load_sped",
    "open_dataset",
    "read_nvm",
]


def detect_kind(path: str | os.PathLike) -> str:
    """The dataset kind of a folder, or FormatError saying what was expected."""
    p = Path(path)
    if not p.exists():
        raise FormatError(p, "dataset folder not found")
    if not p.is_dir():
        raise FormatError(p, "not a folder (a dataset is a folder)")
    if is_robotcar_root(p):
        return "robotcar"
    if is_sped(p):
        return "sped"
    if (p / POSES_CSV).is_file():
        return "folder"
    if is_nordland(p):
        return "nordland"
    if any(f.is_file() and f.suffix.lower() in IMAGE_SUFFIXES for f in p.rglob("*")):
        return "folder"
    raise FormatError(
        p,
        "not a known dataset: expected a RobotCar Seasons root (images/overcast-reference, "
        "3D-models/all-merged/all.nvm), a folder with poses.csv, condition folders with the same "
        "file names (Nordland), query/ + ref/ (SPED), or a folder of images",
    )


def open_dataset(path: str | os.PathLike, kind: str = "auto", **opts: Any) -> Dataset:
    """Read a dataset of any supported kind (``auto`` detects it).

    Options a loader does not take are an error (so typos do not pass silently), except
    that ``None`` values are dropped (handy for CLIs passing unset options) and the generic
    options ``test_poses`` (ground truth of test queries, where a dataset has it) and
    ``missing`` (``"error"``/``"skip"``) are ignored by kinds that do not use them.
    """
    if kind not in KINDS:
        raise ValueError(f"unknown dataset kind {kind!r}; expected one of {', '.join(KINDS)}")
    if kind == "auto":
        kind = detect_kind(path)
    loader = LOADERS[kind]
    opts = {k: v for k, v in opts.items() if v is not None}
    params = inspect.signature(loader).parameters
    opts = {k: v for k, v in opts.items() if k in params or k not in GENERIC_OPTIONS}
    bad = [k for k in opts if k not in params or k == "root"]
    if bad:
        allowed = ", ".join(k for k in params if k != "root")
        raise ValueError(f"option(s) {', '.join(bad)} do not apply to a {kind} dataset (it takes {allowed})")
    return loader(path, **opts)
