"""kapture output: what kapture-localization's steps read (the optional ``[kapture]`` extra).

``nightloc-index --kapture MAP`` writes the database and ``nightloc-run --kapture QUERY`` the
queries as kapture folders, with kapture's own writers:

* ``sensors/sensors.txt``: per camera of a dataset with intrinsics its model (RobotCar
  Seasons: ``PINHOLE`` w h fx fy cx cy; Extended CMU Seasons: ``OPENCV``), named as the
  dataset names the camera (``rear``), width and height from the image header; otherwise one
  ``UNKNOWN_CAMERA`` (width, height) per camera of the database (its first image) and per
  query image size (``query_<W>x<H>``);
* ``sensors/records_camera.txt``: one record per image, named as nightloc names it
  (the dataset's names: ``night/rear/<ts>.jpg``); the timestamp is the image's row
  (the index id in MAP, the query's order in QUERY);
* ``sensors/trajectories.txt``: world-to-camera poses: the database poses in MAP, the
  localization results in QUERY (queries without a pose have none);
* ``reconstruction/global_features/nightloc/``: ``global_features.txt`` (type
  ``nightloc_<model manifest sha256[:12]>``, ``float32``, the descriptor dimension, ``L2``)
  and one ``<image name>.gfeat`` binary per image (kapture's ``image_global_features_to_file``);
* ``pairs.txt`` (QUERY only): the retrieval pairs, ``query, map, score`` per line, best first
  (kapture-localization's pairs-file form, ``kapture_compute_image_pairs.py`` writes the same).

Then, for instance, ``kapture_pose_approximation_from_pairsfile.py --mapping MAP --query QUERY
--pairsfile-path QUERY/pairs.txt -o OUT equal_weighted_barycenter`` and
``kapture_compute_image_pairs.py --mapping MAP --query QUERY`` run on them. Folders are written
atomically (a temporary sibling renamed at the end).
"""

from __future__ import annotations

import os
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ..core.errors import FormatError, ImageError, NightlocError
from ..core.io_utils import atomic_dir
from ..core.outputs import Input, Output, check_outputs
from ..core.pose import Pose
from ..core.records import Dataset
from ..imaging.images import header_size
from ..readers.sources import is_bag_frame, read_many

#: the global-features folder name (kapture's "global features type")
GFEAT_TYPE = "nightloc"
#: the pairs file of a run's kapture
PAIRS_NAME = "pairs.txt"
#: the file an existing kapture output holds (``--overwrite`` replaces only such a folder)
MARKER = "sensors/sensors.txt"
INSTALL = "pip install 'nightloc[kapture]'"


def require_kapture() -> Any:
    """The kapture package, or a one-line NightlocError saying how to install it."""
    try:
        import kapture
        import kapture.io.csv
        import kapture.io.features
    except ImportError:
        raise NightlocError(f"--kapture needs the kapture package: {INSTALL}") from None
    return kapture


def kapture_output(path: str | os.PathLike) -> Output:
    """The ``--kapture`` folder as an output for :func:`~nightloc.runtime.core.outputs.check_outputs`."""
    return Output(Path(path), "--kapture", is_dir=True, marker=MARKER)


def _check_images(images: Path | None, dataset: Path | None, flag: str) -> None:
    """``--images`` must be a folder and go with a kapture dataset."""
    if images is None:
        return
    if dataset is None:
        raise NightlocError(f"--images (a kapture dataset's images folder) goes with {flag} KAPTURE_DIR")
    from ..readers import detect_kind

    kind = detect_kind(dataset)
    if kind != "kapture":
        raise NightlocError(f"--images goes with a kapture dataset; {dataset} ({flag}) is a {kind} dataset")
    if not Path(images).is_dir():
        raise FormatError(images, "--images: not a folder (the kapture dataset's images folder)")


def check_kapture_run(
    kapture: Path | None,
    images: Path | None,
    dataset: Path | None,
    outs: Sequence[Output],
    ins: Sequence[Input],
    overwrite: bool,
) -> None:
    """``nightloc-run --kapture/--images``, before any work: kapture installed, ``--images``
    beside a kapture ``--dataset``, the ``--kapture`` folder writable and apart from the rest."""
    _check_images(images, dataset, "--dataset")
    require_kapture()
    extra: list[Input] = [("--images", images)] if images is not None else []
    if kapture is not None:
        check_outputs([*outs, kapture_output(kapture)], [*ins, *extra], overwrite)


def check_kapture_index(
    kapture: Path | None,
    images: Path | None,
    dataset: Path,
    outs: Sequence[Output],
    model_dir: Path,
    overwrite: bool,
    missing: str = "error",
) -> Path | Dataset:
    """``nightloc-index --kapture/--images``, before any work (as :func:`check_kapture_run`);
    returns the database to index: ``dataset``, or with ``images`` the kapture dataset read
    with its images there."""
    _check_images(images, dataset, "--db")
    require_kapture()
    ins: list[Input] = [("--model", model_dir), ("--db", dataset)]
    if images is not None:
        ins.append(("--images", images))
    if kapture is not None:
        check_outputs([*outs, kapture_output(kapture)], ins, overwrite)
    if images is None:
        return dataset
    from ..readers import open_dataset

    return open_dataset(dataset, "kapture", images=images, missing=missing)


#: (kapture camera model, its parameters after width and height) of one camera
CameraModel = tuple[str, list[float]]


@dataclass(frozen=True)
class KaptureImage:
    """One image of a written kapture (``camera``: its intrinsics, None when unknown)."""

    name: str
    path: Path
    sensor: str
    pose: Pose | None
    descriptor: np.ndarray
    camera: CameraModel | None = None
    #: (width, height) when known (a bag frame, whose path is the bag), else read from the file
    size: tuple[int, int] | None = None


def dataset_cameras(root: str | os.PathLike, kind: str) -> dict[str, CameraModel]:
    """``{camera: (model, parameters)}`` of a dataset whose layout has intrinsics (RobotCar
    Seasons: ``PINHOLE`` fx fy cx cy; Extended CMU Seasons: ``OPENCV`` fx fy cx cy k1 k2 p1 p2);
    {} for the others."""
    root = Path(root)
    if kind == "robotcar":
        from ..readers.robotcar import read_calibration

        return {cam: ("PINHOLE", [k.fx, k.fy, k.cx, k.cy]) for cam, (k, _) in read_calibration(root).items()}
    if kind == "cmu":
        from ..readers.cmu import INTRINSICS, read_intrinsics

        return {cam: ("OPENCV", v[2:]) for cam, v in read_intrinsics(root / INTRINSICS).items()}
    return {}


def _camera_name(path: Path, kind: str) -> str:
    """The camera of a query image of a ``kind`` layout (RobotCar: its folder; CMU: its name)."""
    if kind == "cmu":
        from ..readers.cmu import camera_and_time

        return camera_and_time(path.name)[0]
    return path.parent.name


def check_name(name: str) -> None:
    """kapture's CSV files split on commas and strip blanks: such names cannot be written."""
    if not name or "," in name or name != name.strip() or any(c in name for c in "\r\n"):
        raise ValueError(
            f"image name {name!r} cannot go into a kapture CSV file (empty, comma or blank ends)"
        )


def frame_sizes(sources: Iterable[tuple[Path, str]]) -> dict[tuple[Path, str], tuple[int, int]]:
    """(width, height) of the bag frames among ``sources`` (path, name), one pass per bag."""
    frames = [(Path(p), n) for p, n in sources if is_bag_frame(p, n)]
    return read_many(frames, lambda img: (int(img.shape[1]), int(img.shape[0])))


def _size(path: Path) -> tuple[int, int]:
    try:
        return header_size(path.read_bytes(), path)
    except OSError as e:
        raise ImageError(f"{path}: cannot read its size for kapture's sensors.txt ({e.strerror})") from None


def write_kapture(
    out: str | os.PathLike,
    images: Sequence[KaptureImage],
    type_name: str,
    pairs: Iterable[tuple[str, str, float]] | None = None,
    overwrite: bool = False,
) -> int:
    """Write ``images`` (records, trajectories, global features) and ``pairs`` as a kapture
    folder at ``out`` (atomically); returns the number of images. ``sensor`` must be a camera
    id; all images of one sensor share the first one's size."""
    kapture = require_kapture()
    import kapture.io.csv as kcsv
    import kapture.io.features as kfeat

    for im in images:
        check_name(im.name)
        check_name(im.sensor)
    sensors, records, traj = kapture.Sensors(), kapture.RecordsCamera(), kapture.Trajectories()
    dims = {int(np.asarray(im.descriptor).size) for im in images}
    if len(dims) > 1:
        raise ValueError(f"descriptors of different dimensions {sorted(dims)}")
    dim = dims.pop() if dims else 0
    for ts, im in enumerate(images):
        if im.sensor not in sensors:
            w, h = im.size or _size(im.path)
            model, params = im.camera or ("UNKNOWN_CAMERA", [])
            sensors[im.sensor] = kapture.Camera(getattr(kapture.CameraType, model), [w, h, *params])
        records[ts, im.sensor] = im.name
        if im.pose is not None:
            traj[ts, im.sensor] = kapture.PoseTransform(r=[float(v) for v in im.pose.q], t=im.pose.t.tolist())
    gfeat = kapture.GlobalFeatures(type_name, np.float32, dim, "L2", [im.name for im in images])
    kd = kapture.Kapture(
        sensors=sensors, records_camera=records, trajectories=traj, global_features={GFEAT_TYPE: gfeat}
    )
    with atomic_dir(out, overwrite=overwrite) as tmp:
        kcsv.kapture_to_dir(str(tmp), kd)
        for im in images:
            d = np.asarray(im.descriptor, dtype=np.float32).reshape(-1)
            if not np.isfinite(d).all():
                raise ValueError(f"{im.name}: descriptor has non-finite values")
            f = kfeat.get_global_features_fullpath(GFEAT_TYPE, str(tmp), im.name)
            os.makedirs(os.path.dirname(f), exist_ok=True)
            kfeat.image_global_features_to_file(f, d)
        if pairs is not None:
            rows = []
            for q, m, s in pairs:
                check_name(q)
                check_name(m)
                rows.append((q, m, float(s)))
            with open(tmp / PAIRS_NAME, "w", encoding="utf-8") as fp:
                kcsv.table_to_file(fp, rows, header="# query_image, map_image, score")
    return len(images)


def type_name_of(manifest_hash: str) -> str:
    """The global-features type of a model: ``nightloc_<sha256[:12]>`` (kapture-localization
    refuses to compare features of two types)."""
    return f"nightloc_{manifest_hash[:12]}"


def _cameras_of(root: Path) -> dict[str, CameraModel]:
    """:func:`dataset_cameras` of the dataset folder an index names ({} when it is none)."""
    from ..readers import detect_kind

    try:
        return dataset_cameras(root, detect_kind(root)) if root.is_dir() else {}
    except FormatError:
        return {}


def write_index_kapture(index: Any, out: str | os.PathLike, overwrite: bool = False) -> int:
    """The database of a loaded index (:class:`~nightloc.runtime.index.store.ImageIndex`) as a
    kapture folder (the "mapping" of kapture-localization), with the dataset's intrinsics
    where its layout has them."""
    vecs = index.vectors()
    cams = _cameras_of(Path(str(index.meta.get("dataset", ""))))
    sizes = frame_sizes((Path(r.path), r.name) for r in index.records)
    images = [
        KaptureImage(
            r.name,
            Path(r.path),
            r.camera or "camera",
            r.pose,
            v,
            cams.get(r.camera),
            sizes.get((Path(r.path), r.name)),
        )  # fmt: skip
        for r, v in zip(index.records, vecs, strict=True)
    ]
    return write_kapture(out, images, type_name_of(str(index.meta["model_manifest_sha256"])), None, overwrite)


def write_run_kapture(
    out: str | os.PathLike,
    found: Sequence[Any],
    paths: Sequence[Path],
    manifest_hash: str,
    k: int | None = None,
    overwrite: bool = False,
    layouts: Sequence[tuple[Path, str] | None] | None = None,
) -> int:
    """The localized queries of a run (``found``: :class:`~nightloc.runtime.core.localization.Localization`,
    ``paths`` their image files) as a kapture folder: results as trajectories, descriptors as
    global features, the ``k`` best matches of each (default all kept) as the pairs file.
    ``layouts``: the (root, kind) of each query's dataset, for its camera's intrinsics."""
    images = []
    cams: dict[tuple[Path, str], dict[str, CameraModel]] = {}
    sizes = frame_sizes((Path(p), loc.name) for loc, p in zip(found, paths, strict=True))
    for i, (loc, p) in enumerate(zip(found, paths, strict=True)):
        layout = layouts[i] if layouts is not None else None
        if layout is not None and layout not in cams:
            cams[layout] = dataset_cameras(*layout)
        cam = _camera_name(Path(p), layout[1]) if layout is not None else ""
        model = cams[layout].get(cam) if layout is not None else None
        w, h = sizes.get((Path(p), loc.name)) or _size(Path(p))
        sensor = cam if model is not None else f"query_{w}x{h}"
        images.append(KaptureImage(loc.name, Path(p), sensor, loc.pose, loc.descriptor, model, (w, h)))
    pairs = [
        (loc.name, d, s)
        for loc in found
        for d, s in zip(loc.topk_names[:k], loc.topk_scores[:k], strict=True)
    ]
    return write_kapture(out, images, type_name_of(manifest_hash), pairs, overwrite)
