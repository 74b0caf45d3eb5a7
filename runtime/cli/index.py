"""nightloc-index: the thin command over :func:`nightloc.runtime.index.build.build_index`."""

from __future__ import annotations

import os
import sys
from pathlib import Path
from typing import Any

import click

from ..cli.common import friendly_errors
from ..core.conditions import REFERENCE_CONDITION, ROBOTCAR_CONDITIONS
from ..core.errors import ImageError
from ..core.outputs import Output, check_outputs
from ..core.records import Dataset, ImageRecord
from ..index.base import BACKENDS, DEFAULT_BACKEND, ENGINES
from ..index.build import build_index, build_inputs
from ..index.database import plain_folder_note
from ..index.hnsw import default_ef_text as _default_ef_text
from ..index.options import IndexOptions
from ..index.shards import index_outputs, work_dir_of
from ..index.store import load_index
from .index_bag import bag_records, check_bag_db, parse_frames


# -- CLI ---------------------------------------------------------------------------------
@click.command(context_settings={"help_option_names": ["-h", "--help"]})
@click.option(
    "--model", "model_dir", required=True, type=click.Path(path_type=Path), help="exported model dir"
)
@click.option(
    "--db",
    "dataset",
    required=True,
    type=click.Path(path_type=Path),
    help="dataset root (any reader) or a plain folder of images",
)
@click.option(
    "-o", "--out", "out_dir", required=True, type=click.Path(path_type=Path), help="index dir to write"
)
@click.option(
    "--condition",
    default=None,
    help="condition (or bin) of every database image, e.g. for a plain folder "
    f"({', '.join(ROBOTCAR_CONDITIONS)}); a plain folder without it is taken as "
    f"{REFERENCE_CONDITION}",
)
@click.option(
    "--precision",
    type=click.Choice(["fp32", "int8"]),
    default="fp32",
    show_default=True,
    help="graphs to describe the database with; nightloc-run must use the same",
)
@click.option(
    "--threads",
    type=click.IntRange(1, None),
    metavar="INTEGER",
    default=None,
    help="onnxruntime intra-op threads [default: all cores]",
)
@click.option(
    "--hnsw-m",
    "M",
    type=click.IntRange(2, None),
    metavar="INTEGER",
    default=None,
    help="hnsw: M, the graph degree [default: 16]",
)
@click.option(
    "--ef-construction",
    type=click.IntRange(1, None),
    metavar="INTEGER",
    default=None,
    help="hnsw: ef at construction [default: 200]",
)
@click.option(
    "--ef",
    type=click.IntRange(1, None),
    metavar="INTEGER",
    default=None,
    help=f"hnsw: search ef, stored in index.json [default: by size, {_default_ef_text()}]",
)
@click.option(
    "--shard-size",
    type=click.IntRange(1, None),
    default=None,
    help="images per resumable shard [default: a tenth of the database, 16..256]",
)
@click.option("--strict", is_flag=True, help="fail on the first bad image instead of skipping it")
@click.option(
    "--overwrite", is_flag=True, help="replace an existing INDEX_DIR (once the new one is complete)"
)
@click.option("--restart", is_flag=True, help="discard shards left by an interrupted build")
@click.option(
    "--skip-missing",
    is_flag=True,
    help="leave out images that the dataset's lists name but that do not exist",
)
@click.option(
    "--h5",
    type=click.Path(path_type=Path),
    default=None,
    help="also write hloc's global-descriptor file of the database (needs nightloc[hloc])",
)
@click.option(
    "--kapture",
    type=click.Path(path_type=Path),
    default=None,
    help="also write the database as a kapture folder for kapture-localization (its mapping): "
    "records, poses as trajectories, global features; needs nightloc[kapture]",
)
@click.option(
    "--images",
    "kapture_images",
    type=click.Path(path_type=Path),
    default=None,
    help="the images folder of the kapture dataset --db (kapture's -i/images option), when its "
    "images are not under sensors/records_data/",
)
@click.option(
    "--backend",
    type=click.Choice(list(BACKENDS)),
    default=DEFAULT_BACKEND,
    show_default=True,
    help="search index: hnsw (hnswlib) or faiss (needs nightloc[faiss])",
)
@click.option(
    "--factory",
    default=None,
    help="faiss index factory string, e.g. 'IVF4096,PQ64np' [default: chosen by database size]",
)
@click.option("--nprobe", type=click.IntRange(1, None), default=None, help="faiss IVF lists searched, stored")
@click.option(
    "--refine/--no-refine",
    default=None,
    help="faiss: re-rank the candidates with the raw descriptors (kept beside the codes)",
)
@click.option(
    "--engine",
    type=click.Choice(list(ENGINES)),
    default="local",
    show_default=True,
    help="who describes the shards: this process, or Ray tasks (needs nightloc[ray])",
)
@click.option("--address", default=None, help="ray: cluster address ('auto': a running cluster)")
@click.option("--actors", type=click.IntRange(1, None), default=None, help="ray: describing actors")
@click.option(
    "--topic",
    "topics",
    multiple=True,
    help="a ROS bag --db: an image topic to index (repeat for several cameras); named <topic>/<stamp>",
)
@click.option(
    "--pose-topic",
    default=None,
    help="a ROS bag --db: the vehicle poses (nav_msgs/Odometry, geometry_msgs/PoseStamped, or /tf "
    "with --frames), interpolated at each image stamp and composed with the camera's mount",
)
@click.option("--frames", default=None, help="a /tf --pose-topic: WORLD,VEHICLE frames, e.g. map,base_link")
@click.option(
    "--max-pose-gap",
    type=float,
    default=None,
    help="a ROS bag --db: seconds to the nearest pose on each side of a frame; a frame without is "
    "reported and skipped [default: 0.5]",
)
@click.option(
    "--rig-file",
    type=click.Path(path_type=Path),
    default=None,
    help="a ROS bag --db: the camera mounts (TOML: topic -> camera-to-vehicle) [default: /tf_static]",
)
@click.option("--every", type=click.IntRange(1, None), default=1, help="a ROS bag --db: every N-th frame")
@click.option("--hz", type=float, default=None, help="a ROS bag --db: at most F frames per second per topic")
@click.option("-q", "--quiet", is_flag=True, help="no progress bar")
@friendly_errors
def cli(
    model_dir: Path,
    dataset: Path,
    out_dir: Path,
    condition: str | None,
    precision: str,
    threads: int | None,
    M: int | None,
    ef_construction: int | None,
    ef: int | None,
    shard_size: int | None,
    strict: bool,
    overwrite: bool,
    restart: bool,
    skip_missing: bool,
    h5: Path | None,
    kapture: Path | None,
    kapture_images: Path | None,
    backend: str,
    factory: str | None,
    nprobe: int | None,
    refine: bool | None,
    engine: str,
    address: str | None,
    actors: int | None,
    topics: tuple[str, ...],
    pose_topic: str | None,
    frames: str | None,
    max_pose_gap: float | None,
    rig_file: Path | None,
    every: int,
    hz: float | None,
    quiet: bool,
) -> None:
    """Describe the database of DATASET with MODEL and write a search index to INDEX_DIR.

    DATASET may be a ROS bag (a .bag, a .mcap or a ROS 2 bag folder) with --topic and
    --pose-topic: a posed database of its frames.

    A plain folder of images (no poses.csv) without --condition is taken as the reference
    condition (overcast-reference), without poses. An interrupted build resumes with the same
    command; a finished shard is described again when one of its images changed size, mtime or
    the bytes at its start, middle or end (4 KiB each, sampled: not every byte is compared).
    """
    opts = IndexOptions(  # --nprobe without --backend faiss: refused here, before any work
        condition=condition,
        precision=precision,
        threads=threads,
        shard_size=shard_size,
        strict=strict,
        overwrite=overwrite,
        restart=restart,
        progress=not quiet,
        missing="skip" if skip_missing else "error",
        backend=backend,
        backend_options=_given(
            M=M, ef_construction=ef_construction, ef=ef, factory=factory, nprobe=nprobe, refine=refine
        ),
        engine=engine,
        engine_options=_given(address=address, actors=actors),
    )
    outs = index_outputs(out_dir) + ([Output(h5, "--h5")] if h5 is not None else [])
    check_outputs(outs, build_inputs(model_dir, dataset), overwrite)
    if h5 is not None:
        from ..formats.hloc import require_h5py

        require_h5py()  # a missing h5py is an error before any work
    db: Path | Dataset | list[ImageRecord] = dataset
    bag_opts = {"--frames": frames, "--max-pose-gap": max_pose_gap, "--rig-file": rig_file}
    if check_bag_db(dataset, topics, pose_topic, {**bag_opts, "--every": every != 1, "--hz": hz}):
        assert pose_topic is not None
        pose_opts = {"frames": parse_frames(frames), "every": every, "hz": hz}
        pose_opts |= {"max_pose_gap": max_pose_gap} if max_pose_gap is not None else {}
        if rig_file is not None:
            from ..readers.rosbag_rig import read_rig_file

            pose_opts["mounts"] = read_rig_file(rig_file)
        db = bag_records(dataset, topics, pose_topic, condition, pose_opts, not quiet, _say)
    if kapture is not None or kapture_images is not None:  # runtime/formats/kapture_out.py, before any work
        from ..formats.kapture_out import check_kapture_index

        found = check_kapture_index(
            kapture, kapture_images, dataset, outs, model_dir, overwrite, opts.missing
        )
        db = db if isinstance(db, list) else found
    note = plain_folder_note(dataset, condition) if not isinstance(db, list) else None
    if note:
        click.echo(note, err=True)
    try:
        s = build_index(model_dir, db, out_dir, opts)
    except ImageError as e:
        raise ImageError(f"{e} (--strict; finished shards are kept in {work_dir_of(out_dir)})") from None
    except KeyboardInterrupt:
        work = work_dir_of(out_dir)
        kept = len(list(work.glob("shard_*.npz"))) if work.is_dir() else 0
        click.echo(
            f"interrupted: {kept} finished shard(s) kept in {work}; run the same command again to resume "
            "(--restart discards them)",
            err=True,
        )
        sys.exit(130)
    for path, err in s.skipped:
        click.echo(f"skipped {path}: {err.removeprefix(path + ': ')}", err=True)
    click.echo(s.line())
    if h5 is not None:
        n = write_index_descriptors(out_dir, h5)
        click.echo(f"wrote the hloc descriptors of {n} database images to {h5}")
    if kapture is not None:
        from ..formats.kapture_out import write_index_kapture

        n = write_index_kapture(load_index(out_dir), kapture, overwrite)
        click.echo(f"wrote the kapture of {n} database images (records, poses, global features) to {kapture}")


def _say(line: str) -> None:
    click.echo(line, err=True)


def _given(**options: Any) -> dict[str, Any]:
    """The options the user gave (None: left to the backend or engine)."""
    return {k: v for k, v in options.items() if v is not None}


def write_index_descriptors(index_dir: str | os.PathLike, h5: str | os.PathLike) -> int:
    """hloc's global-descriptor file of an index's database (the vectors HNSW holds)."""
    from ..formats.hloc import write_global_descriptors

    ix = load_index(index_dir)
    vecs = ix.vectors()
    return write_global_descriptors(h5, zip((r.name for r in ix.records), vecs, strict=True))


if __name__ == "__main__":  # pragma: no cover
    cli()
