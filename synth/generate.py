"""``nightloc-synth OUT_DIR [--seed 0] [--image-size 160] [--quick]
[--layout robotcar|aachen|cmu|rosbag] [--extra-night-test N] [--overwrite]``: write a synthetic
day/night world (:mod:`.world`) in a benchmark's layout (:mod:`.robotcar`, :mod:`.aachen`,
:mod:`.cmu`) or as ROS bags (:mod:`.rosbag`), atomically.
"""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
from collections.abc import Callable
from pathlib import Path

import click

from nightloc.runtime.cli.common import friendly_errors
from nightloc.runtime.core.conditions import NIGHT_CONDITIONS, REFERENCE_CONDITION
from nightloc.runtime.core.io_utils import atomic_dir, write_json_atomic
from nightloc.runtime.core.outputs import Output, check_outputs
from nightloc.runtime.core.progress import progress_bar

from .aachen import write_aachen
from .cmu import write_cmu
from .robotcar import write_robotcar
from .rosbag import write_rosbag
from .world import CAMERAS, LOOKS, QUERY_CONDITIONS, ROUTES, SynthConfig, build_world, make_frames

#: dataset layouts nightloc-synth writes
LAYOUTS: tuple[str, ...] = ("robotcar", "aachen", "cmu", "rosbag")


def synthesize(
    out_dir: str | os.PathLike,
    seed: int = 0,
    image_size: int | None = None,
    quick: bool = False,
    overwrite: bool = False,
    config: SynthConfig | None = None,
    progress: Callable[[int], None] | None = None,
    layout: str = "robotcar",
    route: str | None = None,
) -> Path:
    """Write the synthetic world to ``out_dir`` (atomically) and return its path.

    ``config`` overrides everything else; otherwise the default (or ``quick``) config with
    ``seed`` and ``image_size``. ``progress(n)`` is called after every n images written.
    ``layout``: ``robotcar`` (RobotCar Seasons), ``aachen`` (Aachen Day-Night), ``cmu``
    (Extended CMU Seasons) or ``rosbag`` (a ROS 2 MCAP bag per drive, the ``[ros]`` extra).
    ``route``: how the query traversals drive (:data:`ROUTES`).
    """
    if layout not in LAYOUTS:
        raise ValueError(f"unknown layout {layout!r}; expected one of {', '.join(LAYOUTS)}")
    cfg = config or (SynthConfig.quick(seed) if quick else SynthConfig(seed=seed))
    if config is None and image_size is not None:
        cfg.image_size = int(image_size)
    if route is not None:
        cfg = dataclasses.replace(cfg, route=route)
    if cfg.route not in ROUTES:
        raise ValueError(f"unknown route {cfg.route!r}; expected one of {', '.join(ROUTES)}")
    if cfg.image_size < 32:
        raise ValueError(f"image size {cfg.image_size} is too small (at least 32 px)")
    for cond in cfg.conditions:
        if cond not in LOOKS or cond == REFERENCE_CONDITION:
            raise ValueError(f"unknown query condition {cond!r}; known: {', '.join(QUERY_CONDITIONS)}")
    if layout == "rosbag":
        from nightloc.runtime.readers.rosbag import require_rosbags

        require_rosbags()  # before any rendering
    world = build_world(cfg)
    frames = make_frames(cfg, world)
    out_dir = Path(out_dir)
    with atomic_dir(out_dir, overwrite=overwrite) as tmp:
        if layout == "robotcar":
            write_robotcar(tmp, cfg, world, frames, progress)
        else:
            src = tmp / ".robotcar"
            write_robotcar(src, cfg, world, frames, progress)
            if layout == "rosbag":
                counts = write_rosbag(src, tmp, frames)
            else:
                counts = (write_aachen if layout == "aachen" else write_cmu)(src, tmp, cfg.image_size)
            info = json.loads((src / "synth.json").read_text())
            shutil.rmtree(src)
            write_json_atomic(tmp / "synth.json", {**info, **counts, "layout": layout})
    return out_dir


@click.command(context_settings={"help_option_names": ["-h", "--help"]})
@click.argument("out_dir", type=click.Path(file_okay=False))
@click.option("--seed", default=0, show_default=True, help="random seed (same seed, same files)")
@click.option(
    "--image-size",
    type=click.IntRange(32, 2048),
    default=None,
    help="image side in pixels, 32..2048 [default: 160, quick: 96]",
)
@click.option("--quick", is_flag=True, help="a tiny world for unit tests")
@click.option(
    "--layout",
    type=click.Choice(LAYOUTS),
    default="robotcar",
    show_default=True,
    help="dataset layout to write: RobotCar Seasons, Aachen Day-Night, Extended CMU Seasons, or ROS 2 "
    "MCAP bags (one per drive: cameras, /odom, /tf_static; needs nightloc[ros])",
)
@click.option(
    "--route",
    type=click.Choice(ROUTES),
    default="scattered",
    show_default=True,
    help="how each query traversal covers the street: frames at random places, or a drive: forward "
    "at a steady speed, the other way, forward with two stops (for --sequence)",
)
@click.option(
    "--extra-night-test",
    type=click.IntRange(0, 10_000),
    default=0,
    show_default=True,
    help="N more held-out test frames per night condition, at random places (a denser night score; "
    "the other images stay as they are)",
)
@click.option("--overwrite", is_flag=True, help="replace OUT_DIR if it exists")
@friendly_errors
def cli(
    out_dir: str,
    seed: int,
    image_size: int | None,
    quick: bool,
    layout: str,
    route: str,
    extra_night_test: int,
    overwrite: bool,
) -> None:
    """Write a miniature world (day and night conditions) to OUT_DIR, in the RobotCar Seasons,
    Aachen Day-Night or Extended CMU Seasons layout, or as ROS bags."""
    check_outputs([Output(Path(out_dir), "OUT_DIR", is_dir=True, marker="synth.json")], [], overwrite)
    cfg = SynthConfig.quick(seed) if quick else SynthConfig(seed=seed)
    if image_size is not None:
        cfg.image_size = image_size
    cfg.route = route
    cfg.extra_night_test = extra_night_test
    n_night = sum(c in NIGHT_CONDITIONS for c in cfg.conditions)
    n = (cfg.n_reference + cfg.n_queries * len(cfg.conditions) + extra_night_test * n_night) * len(CAMERAS)
    with progress_bar(n, "rendering") as bar:
        synthesize(out_dir, config=cfg, overwrite=overwrite, progress=bar.update, layout=layout)
    info = json.loads((Path(out_dir) / "synth.json").read_text())
    if layout == "aachen":
        click.echo(
            f"wrote {out_dir} (Aachen Day-Night layout): {info['reference_images']} database + "
            f"{info['day_queries']} day / {info['night_queries']} night query images "
            f"({info['image_size']} px), {info['points']} 3D points, {info['train_queries']} query poses "
            f"given, {info['test_queries']} held out"
        )
        return
    if layout == "rosbag":
        click.echo(
            f"wrote {out_dir} (ROS 2 MCAP bags): {info['bags']} drives, {info['bag_images']} images "
            f"({info['image_size']} px) on /cam/<camera>/image_raw/compressed, /odom, /tf_static"
        )
        return
    if layout == "cmu":
        click.echo(
            f"wrote {out_dir} (Extended CMU Seasons layout, {info['slices']} slices): "
            f"{info['reference_images']} database + {info['query_images']} query images "
            f"({info['image_size']} px)"
        )
        return
    click.echo(
        f"wrote {out_dir}: {info['reference_images']} reference + {info['query_images']} query images "
        f"({len(cfg.conditions)} query conditions, {info['image_size']} px), {info['points']} 3D points, "
        f"{info['train_queries']} train / {info['test_queries']} test rear queries"
    )
