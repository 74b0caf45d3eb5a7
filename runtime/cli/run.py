"""nightloc-run: the thin command over :func:`nightloc.runtime.localize.run.run_queries`."""

from __future__ import annotations

import sys
from pathlib import Path

import click

from ..core.conditions import BinTable
from ..core.errors import NightlocError, UnknownConditionError
from ..core.outputs import Input, check_outputs
from ..describe.classifier import AUTO
from ..formats.bag_out import FORMATS, bag_output
from ..index import check_search_options
from ..localize.localizer import Localizer
from ..localize.options import RunOptions
from ..localize.queries import (
    QueryItem,
    check_unique,
    condition_of_path,
    is_glob,
    name_items,
    resolve_inputs,
    robotcar_name,
)
from ..localize.run import run_queries
from ..localize.run_files import (
    default_jsonl,
    run_outputs,
)
from ..readers import find_layout
from ..sequence.params import MODES, SequenceParams
from ..sequence.rig import Rig
from ..sequence.runner import SequenceOptions, check_sequence_values
from .common import friendly_errors
from .run_bag import bag_queries, bag_rig, bags_of, check_bag_options, check_realtime, run_realtime

#: exit status of a run in which no query image could be localized (bad input is 2)
ALL_FAILED_STATUS = 1
#: counts that must be >= 1 (threads, queue, k, ef, nprobe): a non-positive one is a usage error
POSITIVE = click.IntRange(1, None)


# -- CLI ---------------------------------------------------------------------------------
@click.command(context_settings={"help_option_names": ["-h", "--help"]})
@click.argument("images", nargs=-1, required=True)
@click.option(
    "--model", "model_dir", required=True, type=click.Path(path_type=Path), help="exported model dir"
)
@click.option(
    "--index", "index_dir", required=True, type=click.Path(path_type=Path), help="nightloc-index output"
)
@click.option("-o", "--out", required=True, type=click.Path(path_type=Path), help="benchmark result file")
@click.option(
    "--jsonl",
    type=click.Path(path_type=Path),
    default=None,
    help="per-query details [default: OUT with suffix .jsonl]",
)
@click.option(
    "--condition",
    default=None,
    help="condition or bin name of every query; 'auto': the model's condition classifier (or the "
    "built-in day/night one) chooses the bin of each image",
)
@click.option(
    "--auto-fallback",
    type=float,
    default=None,
    help="with --condition auto: when the top bin's probability is below P, describe with the two "
    "most likely bins and keep the better-scoring match (up to 2x the cost)",
)
@click.option(
    "--condition-from-path",
    is_flag=True,
    help="read each query's condition from its path: <condition>/<camera>/<image>",
)
@click.option(
    "--dataset",
    type=click.Path(path_type=Path),
    default=None,
    help="the dataset the queries belong to; its layout names them in the result file "
    "(RobotCar Seasons: camera/<ts>.jpg) [default: the dataset found above the images, else "
    "the names as given]",
)
@click.option(
    "--root",
    type=click.Path(path_type=Path),
    default=None,
    help="base folder of relative paths in a list file [default: the list file's folder]",
)
@click.option(
    "--topk",
    "--top-k",
    "k",
    type=POSITIVE,
    metavar="INTEGER",
    default=10,
    show_default=True,
    help="database matches kept per query",
)
@click.option(
    "--h5",
    type=click.Path(path_type=Path),
    default=None,
    help="also write hloc's global-descriptor file of the queries (needs nightloc[hloc])",
)
@click.option(
    "--report",
    type=click.Path(path_type=Path),
    default=None,
    help="also write a self-contained HTML report: each query, its --top-k matches (green/red "
    "where ground truth exists) and the error distributions",
)
@click.option(
    "--pairs",
    type=click.Path(path_type=Path),
    default=None,
    help="also write hloc's retrieval pairs: 'query db' per line, the --top-k best of each query",
)
@click.option(
    "--kapture",
    type=click.Path(path_type=Path),
    default=None,
    help="also write the queries as a kapture folder for kapture-localization: results as "
    "trajectories, global features, pairs.txt ('query, map, score'); needs nightloc[kapture]",
)
@click.option(
    "--images",
    "kapture_images",
    type=click.Path(path_type=Path),
    default=None,
    help="the images folder of the kapture dataset given with --dataset (kapture's -i/images "
    "option), when its images are not under sensors/records_data/",
)
@click.option(
    "--fuse-topk",
    type=POSITIVE,
    metavar="INTEGER",
    default=1,
    show_default=True,
    help="pose = score-weighted mean of the top-K database poses (1: top-1 pose)",
)
@click.option(
    "--sequence",
    "sequence_mode",
    type=click.Choice(MODES),
    default=None,
    help="localize the queries as time-ordered sequences (a hidden Markov model over the database "
    "images): 'online' answers each frame from the frames before it (what a robot has in real time), "
    "'offline' from the whole sequence (forward-backward smoothing)",
)
@click.option(
    "--rig",
    is_flag=True,
    help="the cameras that share a timestamp are one vehicle observation (RobotCar Seasons layout: "
    "<condition>/<camera>/<timestamp>.jpg, extrinsics from --dataset or the dataset above the images)",
)
@click.option(
    "--max-gap",
    type=float,
    default=None,
    help=f"seconds between two frames that start a new sequence [default: {SequenceOptions.max_gap:g}]",
)
@click.option(
    "--max-step",
    type=float,
    default=None,
    help="the fastest motion the sequence model considers, in database spacings per frame "
    "(place set: database frames; posed database: its median image spacing), either direction "
    f"[default: {SequenceParams.max_step:g}]",
)
@click.option(
    "--seq-topk",
    type=int,
    default=None,
    help="database candidates per frame for the sequence model (states outside get a floor) "
    f"[default: {SequenceParams.topk}]",
)
@click.option(
    "--precision",
    type=click.Choice(["fp32", "int8"]),
    default="fp32",
    show_default=True,
    help="graphs to run; must be the precision the index was built with",
)
@click.option(
    "--threads",
    type=POSITIVE,
    metavar="INTEGER",
    default=None,
    help="onnxruntime intra-op threads [default: all cores]",
)
@click.option(
    "--ef",
    type=POSITIVE,
    metavar="INTEGER",
    default=None,
    help="HNSW search ef [default: the index's, see index.json]",
)
@click.option(
    "--nprobe",
    type=POSITIVE,
    metavar="INTEGER",
    default=None,
    help="faiss IVF lists searched [default: the index's, see index.json]",
)
@click.option(
    "--queue",
    "queue_size",
    type=POSITIVE,
    metavar="INTEGER",
    default=8,
    show_default=True,
    help="images decoded ahead",
)
@click.option(
    "--topic",
    "topics",
    multiple=True,
    help="ROS bags: an image topic to localize (sensor_msgs/Image or CompressedImage; repeat for "
    "several cameras); the results are named <topic>/<19-digit ns stamp>",
)
@click.option("--every", type=POSITIVE, metavar="INTEGER", default=1, help="ROS bags: every N-th frame")
@click.option("--hz", type=float, default=None, help="ROS bags: at most F frames per second per topic")
@click.option(
    "--rig-file",
    type=click.Path(path_type=Path),
    default=None,
    help="ROS bags with --rig: the mounts (TOML: topic -> camera-to-vehicle) [default: /tf_static]",
)
@click.option(
    "--bag-out",
    type=click.Path(path_type=Path),
    default=None,
    help="ROS bags: also write the poses as a bag (PoseStamped camera-to-world on "
    "/nightloc/<camera>/pose, Float32 score; with --rig the vehicle too)",
)
@click.option(
    "--bag-out-format",
    type=click.Choice(FORMATS),
    default=None,
    help="--bag-out's format [default: ros1 for a .bag path, else mcap]",
)
@click.option(
    "--realtime",
    is_flag=True,
    help="ROS bags: replay one topic at its recorded rate into the online sequence localizer, "
    "dropping the frames it cannot keep up with; reports frames used / dropped and latency",
)
@click.option("--strict", is_flag=True, help="fail on the first bad image instead of skipping it")
@click.option("--overwrite", is_flag=True, help="replace existing OUT and JSONL files")
@click.option("-q", "--quiet", is_flag=True, help="no progress bar")
@friendly_errors
def cli(
    images: tuple[str, ...],
    model_dir: Path,
    index_dir: Path,
    out: Path,
    jsonl: Path | None,
    condition: str | None,
    auto_fallback: float | None,
    condition_from_path: bool,
    dataset: Path | None,
    root: Path | None,
    k: int,
    h5: Path | None,
    pairs: Path | None,
    kapture: Path | None,
    kapture_images: Path | None,
    report: Path | None,
    fuse_topk: int,
    sequence_mode: str | None,
    rig: bool,
    max_gap: float | None,
    max_step: float | None,
    seq_topk: int | None,
    precision: str,
    threads: int | None,
    ef: int | None,
    nprobe: int | None,
    topics: tuple[str, ...],
    every: int,
    hz: float | None,
    rig_file: Path | None,
    bag_out: Path | None,
    bag_out_format: str | None,
    realtime: bool,
    queue_size: int,
    strict: bool,
    overwrite: bool,
    quiet: bool,
) -> None:
    """Localize IMAGES (folders, globs, list files or image files; or ROS bags with --topic)
    against INDEX with MODEL.

    Exit status: 0 when at least one query was localized or retrieved, 1 when every query
    image failed, 2 for bad input (nothing is written then).
    """
    if (condition is None) == (not condition_from_path):
        raise NightlocError("give exactly one of --condition NAME or --condition-from-path")
    if auto_fallback is not None and condition != AUTO:
        raise NightlocError("--auto-fallback goes with --condition auto")
    check_search_options(index_dir, ef=ef, nprobe=nprobe)  # --nprobe on an HNSW index: before any work
    jsonl = jsonl or default_jsonl(out)
    bags = bags_of(images, topics)
    check_bag_options(bags, every, hz, rig_file, rig, bag_out, bag_out_format, condition_from_path)
    bag_outs = [bag_output(bag_out, bag_out_format)] if bag_out is not None else []
    if realtime:
        others = {"--rig": rig, "--sequence offline": sequence_mode == "offline", "--h5": h5}
        check_realtime(bags, topics, {**others, "--pairs": pairs, "--report": report, "--kapture": kapture})
        check_sequence_values(max_gap, max_step, seq_topk)
        ins = _cli_inputs(model_dir, index_dir, root, images, [], dataset)
        check_outputs(run_outputs(out, jsonl) + bag_outs, ins, overwrite)
        loc = Localizer(model_dir, index_dir, precision=precision, threads=threads, k=k, ef=ef, nprobe=nprobe)
        _conditions([], condition, False, loc.describer.manifest.bin_table)  # an unknown condition: an error
        params = _sequence_options("online", False, max_gap, max_step, seq_topk, [], None)
        assert params is not None and bags is not None and condition is not None
        outs = (out, jsonl, bag_out)
        rep = run_realtime(
            loc, bags[0], topics[0], condition, outs, params, ins, bag_out_format, overwrite, (every, hz)
        )
        click.echo(rep.line())
        click.echo(f"wrote the {rep.used} used frames' results -> {out}, {jsonl}")
        if bag_out is not None:
            click.echo(f"wrote the poses as a bag to {bag_out}")
        return
    items = resolve_inputs(images, root) if bags is None else []  # a bag is read after the checks
    ins = _cli_inputs(model_dir, index_dir, root, images, items, dataset)
    check_outputs(run_outputs(out, jsonl, h5, pairs, report) + bag_outs, ins, overwrite)
    if kapture is not None or kapture_images is not None:  # runtime/formats/kapture_out.py
        from ..formats.kapture_out import check_kapture_run

        check_kapture_run(
            kapture, kapture_images, dataset, run_outputs(out, jsonl, h5, pairs, report), ins, overwrite
        )
    if h5 is not None:
        from ..formats.hloc import require_h5py

        require_h5py()  # a missing h5py is an error before any work
    the_rig = bag_rig(bags, topics, rig_file) if bags is not None and rig else None  # mounts first
    if bags is not None:
        items = bag_queries(bags, topics, every, hz, not quiet, lambda m: click.echo(m, err=True))
    loc = Localizer(
        model_dir,
        index_dir,
        precision=precision,
        threads=threads,
        k=k,
        fuse_topk=fuse_topk,
        ef=ef,
        nprobe=nprobe,
        auto_fallback=auto_fallback,
    )
    if condition == AUTO:
        click.echo(f"--condition auto: {loc.classifier.name}", err=True)
    items, conds = _conditions(items, condition, condition_from_path, loc.describer.manifest.bin_table)
    if bags is None:  # a bag's frames keep their topic/stamp names
        items, notes = name_items(items, dataset, condition_from_path, images=kapture_images)
        for line in notes:
            click.echo(line, err=True)
    check_unique(items)
    seq = _sequence_options(sequence_mode, rig, max_gap, max_step, seq_topk, items, dataset, the_rig)
    options = RunOptions(
        jsonl=jsonl,
        h5=h5,
        pairs=pairs,
        report=report,
        kapture=kapture,
        dataset=dataset,
        sequence=seq,
        strict=strict,
        overwrite=overwrite,
        progress=not quiet,
        queue_size=queue_size,
        bag_out=bag_out,
        bag_out_format=bag_out_format,
    )
    s = run_queries(loc, items, conds, out, options, log=lambda m: click.echo(m, err=True))
    for path, err in s.failed:
        if path not in s.reported:
            click.echo(f"skipped {path}: {err.removeprefix(path + ': ')}", err=True)
    if s.sequence is not None and seq is not None:
        for line in s.sequence.notes:
            click.echo(f"note: {line}", err=True)
        click.echo(s.sequence.line(seq))
    click.echo(s.line(out, jsonl))
    for path, what in (
        (h5, "hloc query descriptors"),
        (pairs, "hloc retrieval pairs"),
        (kapture, "kapture queries, results and pairs"),
        (report, "report"),
        (bag_out, f"{s.bag_poses} poses as a bag"),
    ):
        if path is not None and not s.all_failed:
            click.echo(f"wrote the {what} to {path}")
    note = s.no_pose_note(jsonl)
    if note:
        click.echo(note, err=True)
    if s.all_failed:
        click.echo(f"Error: {s.failure_line()}", err=True)
        sys.exit(ALL_FAILED_STATUS)


def _sequence_options(
    mode: str | None,
    rig: bool,
    max_gap: float | None,
    max_step: float | None,
    topk: int | None,
    items: list[QueryItem],
    dataset: Path | None,
    the_rig: Rig | None = None,
) -> SequenceOptions | None:
    """``--sequence``/``--rig`` as options (None: every image alone); the rig's extrinsics
    ``the_rig`` (a bag's), else from ``--dataset`` or the RobotCar Seasons root above the first
    query. The sequence options are checked whether or not they are used, and need
    ``--sequence`` or ``--rig``."""
    check_sequence_values(max_gap, max_step, topk)  # the check SequenceOptions makes, also unused
    given = {"--max-gap": max_gap, "--max-step": max_step, "--seq-topk": topk}
    if mode is None and not rig:
        used = [flag for flag, value in given.items() if value is not None]
        if used:
            raise NightlocError(f"{', '.join(used)} go(es) with --sequence or --rig")
        return None
    defaults = SequenceParams()
    params = SequenceParams(
        topk=topk if topk is not None else defaults.topk,
        max_step=max_step if max_step is not None else defaults.max_step,
    )
    if rig and the_rig is None:
        root = dataset
        if root is None and items:
            layout = find_layout(items[0].path)
            root = layout[0] if layout is not None and layout[1] == "robotcar" else None
        if root is None:
            raise NightlocError(
                "--rig needs the rig's extrinsics: give --dataset ROOT (a RobotCar Seasons layout with "
                "extrinsics/<camera>_extrinsics.txt), or query images inside such a root"
            )
        the_rig = Rig.from_dataset(root)
    gap = SequenceOptions.max_gap if max_gap is None else max_gap
    return SequenceOptions(mode, params, gap, the_rig)


def _cli_inputs(
    model_dir: Path,
    index_dir: Path,
    root: Path | None,
    specs: tuple[str, ...],
    items: list[QueryItem],
    dataset: Path | None = None,
) -> list[Input]:
    """Every input of a run: model, index, list-file root, query folders / list files, images."""
    ins: list[Input] = [("--model", model_dir), ("--index", index_dir)]
    if root is not None:
        ins.append(("--root", root))
    if dataset is not None:
        ins.append(("--dataset", dataset))
    ins += [("IMAGES", s) for s in specs if not is_glob(s)]
    ins += [("query image", p) for p in dict.fromkeys(it.path for it in items)]
    return ins


def _conditions(
    items: list[QueryItem], condition: str | None, from_path: bool, table: BinTable
) -> tuple[list[QueryItem], list[str]]:
    """(items, their conditions): from ``--condition`` or from each path."""
    if from_path:
        conds = [condition_of_path(it.path, table) for it in items]
        return [QueryItem(it.path, robotcar_name(it.path), source=it.source) for it in items], conds
    assert condition is not None
    if condition == AUTO:
        return items, [AUTO] * len(items)
    try:
        table.bin_of(condition)
    except UnknownConditionError:
        names = ", ".join(dict.fromkeys([*table.conditions, *table.names]))  # a bin may name a condition
        raise UnknownConditionError(
            f"unknown condition {condition!r}; valid names: {names}, or auto"
        ) from None
    return items, [condition] * len(items)


if __name__ == "__main__":  # pragma: no cover
    cli()
