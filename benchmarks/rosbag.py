"""A bag's frames through ``nightloc-run`` next to the same frames from a folder (2 cores).

The synthetic world (``nightloc-synth --route drive``) gives a night drive of three cameras.
Driven ``--laps`` times round (each lap timed after the last: a drive of realistic length, 20
laps = 720 frames), its JPEG files are laid out as a folder (hard links named by their new
timestamps) and written into a ROS 2 MCAP bag with rosbags' own writer, so both runs see the
same bytes. An off-the-shelf EfficientNet-Lite0 exported at ``--side`` px indexes the day
folder; the drive is then localized with ``--sequence online`` from the folder (a list file in
time order) and from the bag (``--topic`` x 3), alternating, ``--repeats`` times each.

Reported per source: frames per second of the run's own loop (its summary line: decode,
describe, search, sequence) and the JSONL's mean decode time. For the bag, what reading it costs
a run, measured apart in this process as the run does it: the topic listing (one open), the
pass that lists the frames, and the pass that streams them (each opens the bag and deserialises
every message; the pixels' JPEG decode is left out, a folder run pays it too), as a share of the
bag run's loop; and rosbags' import, paid once per process before the loop. Both runs must give
every frame the same pose (same pixels).

    python benchmarks/rosbag.py --json benchmarks/results/rosbag.json
"""

from __future__ import annotations

import sys
from pathlib import Path

if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.common import limit_cores_from_argv  # noqa: E402

CORE_INFO = limit_cores_from_argv()

import json  # noqa: E402
import os  # noqa: E402
import re  # noqa: E402
import subprocess  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from typing import Any  # noqa: E402

import click  # noqa: E402

from benchmarks.common import cores, log, machine_info, machine_line, result_doc, write_result  # noqa: E402

TOPICS = tuple(f"/cam/{c}/image_raw/compressed" for c in ("left", "rear", "right"))
BIN = Path(sys.executable).parent


def _run(cmd: list[str]) -> str:
    """Run a nightloc command; its stdout (a failure is an error with its stderr)."""
    p = subprocess.run([str(BIN / cmd[0]), *cmd[1:]], capture_output=True, text=True, timeout=1800)
    if p.returncode != 0:
        raise click.ClickException(f"{' '.join(cmd)} failed:\n{p.stderr[-2000:]}")
    return p.stdout


def _loop_seconds(stdout: str) -> tuple[int, float]:
    """(frames localized, seconds) from nightloc-run's summary line."""
    m = re.search(r"localized (\d+)/\d+ images .*? in ([0-9.]+) s", stdout)
    if not m:
        raise click.ClickException(f"no summary line in nightloc-run's output:\n{stdout[-1000:]}")
    return int(m.group(1)), float(m.group(2))


def _mean_stage_ms(jsonl: Path) -> dict[str, float]:
    """Mean milliseconds per frame of each stage in the JSONL's timings (decode, describe, ...)."""
    rows = [json.loads(line).get("timings_ms", {}) for line in jsonl.read_text().splitlines()]
    stages = sorted({k for r in rows for k in r})
    return {k: sum(r.get(k, 0.0) for r in rows) / max(1, len(rows)) for k in stages}


def _lapped(world: Path, out: Path, laps: int) -> list[tuple[str, int, Path]]:
    """The night drive ``laps`` times round, in time order: (camera, timestamp us, JPEG file)."""
    night = world / "images" / "night"
    frames = sorted((p.parent.name, int(p.stem), p) for p in night.glob("*/*.jpg"))
    frames.sort(key=lambda f: (f[1], f[0]))
    stamps = sorted({f[1] for f in frames})
    period = (stamps[-1] - stamps[0]) // max(1, len(stamps) - 1)
    lap = stamps[-1] - stamps[0] + period
    out_frames = []
    for k in range(laps):
        for cam, ts, path in frames:
            dst = out / cam / f"{ts + k * lap}.jpg"
            dst.parent.mkdir(parents=True, exist_ok=True)
            os.link(path, dst)
            out_frames.append((cam, ts + k * lap, dst))
    return out_frames


def _write_bag(frames: list[tuple[str, int, Path]], bag: Path) -> None:
    """The frames as CompressedImage messages on /cam/<camera>/image_raw/compressed (MCAP)."""
    from nightloc.synth.rosbag import BagWriter, image_topic

    with BagWriter(bag, "mcap") as w:
        for cam, ts, path in frames:
            msg = w.compressed(ts * 1000, f"{cam}_optical", path.read_bytes())
            w.write(image_topic(cam), "sensor_msgs/msg/CompressedImage", ts * 1000, msg)


#: run in a fresh process (nothing cached): what a run spends reading the bag, pixels not decoded:
#: the topic listing (an open), the listing pass and the streaming pass (an open and every
#: message deserialised, each), and one more open alone
_READING = """
import json, sys, time
from nightloc.runtime.readers import BagImages, open_bag
bag, topics = sys.argv[1], sys.argv[2:]
t0 = time.perf_counter()
images = BagImages(bag, topics, decode=False)
t1 = time.perf_counter()
n = sum(1 for _ in images)
t2 = time.perf_counter()
sum(1 for _ in images)
t3 = time.perf_counter()
with open_bag(bag):
    pass
t4 = time.perf_counter()
times = {"listing_s": t1 - t0, "pass_s": t2 - t1, "stream_s": t3 - t2, "open_s": t4 - t3}
print(json.dumps({"frames": n, **times}))
"""


def _bag_reading(bag: Path) -> dict[str, float]:
    """:data:`_READING`'s times for ``bag``."""
    p = subprocess.run([sys.executable, "-c", _READING, str(bag), *TOPICS], capture_output=True, text=True)
    if p.returncode != 0:
        raise click.ClickException(f"reading {bag} failed:\n{p.stderr[-2000:]}")
    return json.loads(p.stdout)


def _import_s() -> float:
    """Seconds to import rosbags' reader and typestore in a fresh process."""
    code = (
        "import time; t = time.perf_counter(); import rosbags.highlevel, rosbags.typesys; "
        "from rosbags.typesys import Stores, get_typestore; get_typestore(Stores.ROS2_HUMBLE); "
        "print(time.perf_counter() - t)"
    )
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    return float(p.stdout)


def _poses(results: Path) -> list[str]:
    """The pose columns of a result file, in its order."""
    return [line.split(maxsplit=1)[1] for line in results.read_text().splitlines() if line.strip()]


def _median(xs: list[float]) -> float:
    return sorted(xs)[len(xs) // 2]


@click.command()
@click.option("--side", type=int, default=320, show_default=True, help="deployed image side")
@click.option("--laps", type=int, default=20, show_default=True, help="times round the night drive")
@click.option("--repeats", type=int, default=3, show_default=True, help="runs per source, alternating")
@click.option("--json", "json_out", type=click.Path(path_type=Path), default=None)
@click.option("--cores", "n_cores", type=int, default=2, show_default=True, help="CPU cores to use")
def main(side: int, laps: int, repeats: int, json_out: Path | None, n_cores: int) -> None:
    started = time.time()
    machine = machine_info()
    log(machine_line(machine))
    with tempfile.TemporaryDirectory(prefix="nl-bag-") as td:
        tmp = Path(td)
        world = tmp / "world"
        _run(["nightloc-synth", str(world), "--image-size", str(side), "--route", "drive"])
        ckpt, model, index = tmp / "m.pt", tmp / "model", tmp / "index"
        _run(["nightloc-train", "init", "--arch", "efficientnet_lite0", "--n-specific", "0",
              "--max-side", str(side), "--scales", "1", "-o", str(ckpt)])  # fmt: skip
        _run(["nightloc-export", str(ckpt), "-o", str(model)])
        _run(["nightloc-index", "--model", str(model), "--db", str(world), "-o", str(index), "-q"])
        folder, bag = tmp / "drive", tmp / "drive_bag"
        frames = _lapped(world, folder, laps)
        _write_bag(frames, bag)
        listing = tmp / "drive.txt"
        listing.write_text("".join(f"{cam}/{ts}.jpg\n" for cam, ts, _ in frames))
        common = ["--condition", "night", "--model", str(model), "--index", str(index),
                  "--sequence", "online", "--threads", str(cores()), "--overwrite", "-q"]  # fmt: skip
        sources = {
            "folder": [str(listing), "--root", str(folder)],
            "bag": [str(bag), *[a for t in TOPICS for a in ("--topic", t)]],
        }
        runs: dict[str, list[dict[str, float]]] = {k: [] for k in sources}
        for i in range(repeats):
            for name, args in sources.items():
                res = tmp / f"{name}.txt"
                n, secs = _loop_seconds(_run(["nightloc-run", *args, *common, "-o", str(res)]))
                runs[name].append(
                    {"frames": n, "loop_s": secs, "stage_ms": _mean_stage_ms(res.with_suffix(".jsonl"))}
                )
                stages = ", ".join(f"{k} {v:.1f}" for k, v in runs[name][-1]["stage_ms"].items())
                log(
                    f"run {i + 1}/{repeats} {name}: {n} frames in {secs:.2f} s "
                    f"({n / secs:.1f} frames/s); ms per frame: {stages}"
                )
        same = _poses(tmp / "folder.txt") == _poses(tmp / "bag.txt")
        reading = [_bag_reading(bag) for _ in range(repeats)]
        imports = [_import_s() for _ in range(repeats)]
    results: dict[str, Any] = {}
    for name, rs in runs.items():
        loop = _median([r["loop_s"] for r in rs])
        results[name] = {
            "frames": rs[0]["frames"],
            "loop_s_median": loop,
            "frames_per_s": rs[0]["frames"] / loop,
            "stage_ms_mean": {k: sum(r["stage_ms"][k] for r in rs) / len(rs) for k in rs[0]["stage_ms"]},
            "runs": rs,
        }
    b = results["bag"]
    med = {k: _median([r[k] for r in reading]) for k in ("listing_s", "pass_s", "stream_s", "open_s")}
    b["reading"] = {**{f"{k}_median": v for k, v in med.items()}, "runs": reading}
    total = med["listing_s"] + med["pass_s"] + med["stream_s"]
    b["read_s"] = total
    b["read_share_of_run"] = total / b["loop_s_median"]
    b["read_per_frame_ms"] = 1000 * (med["pass_s"] + med["stream_s"] - 2 * med["open_s"]) / b["frames"]
    b["import_s_median"] = _median(imports)
    results["same_poses"] = same
    for name in sources:
        r = results[name]
        log(
            f"{name}: {r['frames_per_s']:.1f} frames/s ({r['frames']} frames, "
            f"loop {r['loop_s_median']:.2f} s; ms per frame: "
            + ", ".join(f"{k} {v:.2f}" for k, v in r["stage_ms_mean"].items())
            + ")"
        )
    log(
        f"reading the bag (topic listing + listing pass + streaming pass, pixels not decoded): "
        f"{total:.3f} s = {100 * b['read_share_of_run']:.1f} % of the bag run; each open "
        f"{med['open_s'] * 1000:.0f} ms, {b['read_per_frame_ms']:.2f} ms per frame over both passes; "
        f"importing rosbags {b['import_s_median']:.2f} s once per process"
    )
    if json_out is not None:
        params = {"side": side, "laps": laps, "repeats": repeats, "topics": list(TOPICS), "cores": CORE_INFO}
        write_result(json_out, result_doc("rosbag", params, results, started, machine))
    if not same:
        raise click.ClickException("the bag run and the folder run gave different poses for the same pixels")


if __name__ == "__main__":
    main()
