"""A bag's frames through ``nightloc-run`` next to the same frames from a folder (2 cores).

The synthetic world is written twice with the same seed, as RobotCar-layout folders and as
ROS 2 MCAP bags (``nightloc-synth --layout rosbag`` stores the folder layout's JPEG bytes), so
both runs see the same pixels. An off-the-shelf EfficientNet-Lite0 exported at ``--side`` px
indexes the day folder; the night drive's three cameras are then localized with
``--sequence online``, from the folder (a list file in time order) and from the bag
(``--topic`` x 3), alternating, ``--repeats`` times each. Reported per source: frames per
second of the run's own loop (its summary line: decode, describe, search, sequence), the
JSONL's mean decode time, and for the bag the cost of reading it: one pass over the bag's
messages without decoding the pixels (what the bag adds over reading files), as a share of
the run, whole and without opening the bag (paid once per run, whatever the drive's length).
The night and day R@1 at (5 m, 10 deg) of both runs must be equal (same pixels).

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
import re  # noqa: E402
import subprocess  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from typing import Any  # noqa: E402

import click  # noqa: E402

from benchmarks.common import cores, log, machine_info, machine_line, result_doc, write_result  # noqa: E402
from nightloc.runtime.readers import BagImages, open_bag  # noqa: E402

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


def _mean_decode_ms(jsonl: Path) -> float:
    rows = [json.loads(line) for line in jsonl.read_text().splitlines()]
    vals = [r["timings_ms"]["decode"] for r in rows if "decode" in r.get("timings_ms", {})]
    return sum(vals) / max(1, len(vals))


def _night_rate(results: Path, gt: Path, tmp: Path) -> float:
    out = tmp / (results.stem + ".eval.json")
    _run(["nightloc-eval", str(results), "--gt", str(gt), "--json", str(out), "--overwrite"])
    summ = json.loads(out.read_text())["poses"]["summary"]
    return float(summ["night-all"]["localized_pct"][2])


@click.command()
@click.option("--side", type=int, default=320, show_default=True, help="deployed image side")
@click.option("--repeats", type=int, default=5, show_default=True, help="runs per source, alternating")
@click.option("--json", "json_out", type=click.Path(path_type=Path), default=None)
@click.option("--cores", "n_cores", type=int, default=2, show_default=True, help="CPU cores to use")
def main(side: int, repeats: int, json_out: Path | None, n_cores: int) -> None:
    started = time.time()
    machine = machine_info()
    log(machine_line(machine))
    with tempfile.TemporaryDirectory(prefix="nl-bag-") as td:
        tmp = Path(td)
        world, bags = tmp / "world", tmp / "bags"
        _run(["nightloc-synth", str(world), "--image-size", str(side), "--route", "drive"])
        _run(
            ["nightloc-synth", str(bags), "--image-size", str(side), "--route", "drive", "--layout", "rosbag"]
        )
        ckpt, model, index = tmp / "m.pt", tmp / "model", tmp / "index"
        _run(["nightloc-train", "init", "--arch", "efficientnet_lite0", "--n-specific", "0",
              "--max-side", str(side), "--scales", "1", "-o", str(ckpt)])  # fmt: skip
        _run(["nightloc-export", str(ckpt), "-o", str(model)])
        _run(["nightloc-index", "--model", str(model), "--db", str(world), "-o", str(index), "-q"])
        night = world / "images" / "night"
        frames = sorted((p for p in night.glob("*/*.jpg")), key=lambda p: (p.stem, p.parent.name))
        listing = tmp / "night.txt"
        listing.write_text("".join(f"{p.relative_to(night)}\n" for p in frames))
        common = ["--condition", "night", "--model", str(model), "--index", str(index),
                  "--sequence", "online", "--threads", str(cores()), "--overwrite", "-q"]  # fmt: skip
        sources = {
            "folder": [str(listing), "--root", str(night)],
            "bag": [str(bags / "night"), *[a for t in TOPICS for a in ("--topic", t)]],
        }
        runs: dict[str, list[dict[str, float]]] = {k: [] for k in sources}
        for i in range(repeats):
            for name, args in sources.items():
                res = tmp / f"{name}.txt"
                n, secs = _loop_seconds(_run(["nightloc-run", *args, *common, "-o", str(res)]))
                runs[name].append(
                    {"frames": n, "loop_s": secs, "decode_ms": _mean_decode_ms(res.with_suffix(".jsonl"))}
                )
                log(f"run {i + 1}/{repeats} {name}: {n} frames in {secs:.2f} s ({n / secs:.1f} frames/s)")
        reads, opens = [], []
        for _ in range(repeats):
            t0 = time.perf_counter()
            count = sum(1 for _ in BagImages(bags / "night", list(TOPICS), decode=False))
            reads.append(time.perf_counter() - t0)
            t0 = time.perf_counter()
            with open_bag(bags / "night"):
                pass
            opens.append(time.perf_counter() - t0)
        rates = {
            "folder": _night_rate(tmp / "folder.txt", world, tmp),
            "bag": _night_rate(tmp / "bag.txt", bags, tmp),
        }
    results: dict[str, Any] = {}
    for name, rs in runs.items():
        loop = sorted(r["loop_s"] for r in rs)[len(rs) // 2]
        results[name] = {
            "frames": rs[0]["frames"],
            "loop_s_median": loop,
            "frames_per_s": rs[0]["frames"] / loop,
            "decode_ms_mean": sum(r["decode_ms"] for r in rs) / len(rs),
            "night_5m10deg_pct": rates[name],
            "runs": rs,
        }
    read = sorted(reads)[len(reads) // 2]
    results["bag"]["read_pass_s_median"] = read
    results["bag"]["read_pass_frames"] = count
    results["bag"]["read_share_of_run"] = read / results["bag"]["loop_s_median"]
    opened = sorted(opens)[len(opens) // 2]
    results["bag"]["open_s_median"] = opened
    results["bag"]["read_per_frame_ms_after_open"] = 1000 * (read - opened) / max(1, count)
    results["bag"]["read_share_after_open"] = (read - opened) / results["bag"]["loop_s_median"]
    for name in sources:
        r = results[name]
        log(
            f"{name}: {r['frames_per_s']:.1f} frames/s ({r['frames']} frames, "
            f"loop {r['loop_s_median']:.2f} s, decode {r['decode_ms_mean']:.2f} ms/frame), "
            f"night (5m,10deg) {r['night_5m10deg_pct']:.1f} %"
        )
    log(
        f"reading the bag (one pass over its messages, pixels not decoded): {read:.3f} s = "
        f"{100 * results['bag']['read_share_of_run']:.1f} % of the run; opening the bag {opened:.3f} s, "
        f"the rest {results['bag']['read_per_frame_ms_after_open']:.2f} ms per frame = "
        f"{100 * results['bag']['read_share_after_open']:.1f} % of the run"
    )
    if json_out is not None:
        params = {"side": side, "repeats": repeats, "topics": list(TOPICS), "cores": CORE_INFO}
        write_result(json_out, result_doc("rosbag", params, results, started, machine))
    if rates["folder"] != rates["bag"]:
        raise click.ClickException(
            f"the bag run scored {rates['bag']} % but the folder run {rates['folder']} %"
        )


if __name__ == "__main__":
    main()
