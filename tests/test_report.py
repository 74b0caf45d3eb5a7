"""nightloc-run --report: a self-contained HTML report, checked in headless Chromium."""

from __future__ import annotations

import re
import shutil
import subprocess
from pathlib import Path

import pytest
from click.testing import CliRunner

from nightloc.runtime.cli.run import cli as run_cli
from nightloc.runtime.core.pose import Pose
from nightloc.runtime.core.records import ImageRecord
from nightloc.runtime.formats.report import correct
from nightloc.runtime.index import build_index
from nightloc.synth import synthesize
from tiny_model import make_tiny_model

CHROMIUM_FLAGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
]


def chromium() -> str:
    exe = shutil.which("chromium") or shutil.which("chromium-browser")
    if exe is None:
        pytest.skip("Chromium not installed (.ci/run installs Debian's chromium; apt-get install chromium)")
    return exe


@pytest.fixture(scope="module")
def report_run(tmp_path_factory):
    """The issue's one call: result file, hloc pairs and descriptors, and the report."""
    root = tmp_path_factory.mktemp("report")
    world = synthesize(root / "world", seed=3, quick=True)
    model = make_tiny_model(root / "m")
    build_index(model, world, root / "idx", threads=1)
    night = world / "images" / "night" / "rear"
    args = [str(night), "--condition", "night", "--model", str(model), "--index", str(root / "idx")]
    out = ["-o", str(root / "r.txt"), "--pairs", str(root / "p.txt"), "--top-k", "5"]
    out += ["--h5", str(root / "q.h5"), "--report", str(root / "report.html"), "--threads", "1", "-q"]
    r = CliRunner().invoke(run_cli, [*args, *out])
    assert r.exit_code == 0, r.output
    return {"root": root, "n": len(list(night.iterdir())), "output": r.output}


def test_one_call_writes_every_output(report_run):
    root, n = report_run["root"], report_run["n"]
    names = [line.split()[0] for line in (root / "r.txt").read_text().splitlines()]
    assert len(names) == n and all(x.startswith("rear/") for x in names)
    assert len((root / "p.txt").read_text().splitlines()) == 5 * n
    assert (root / "q.h5").stat().st_size > 0
    doc = (root / "report.html").read_text()
    assert doc.count('<tr class="q">') == n
    assert len(re.findall(r'<img src="data:image/jpeg;base64,', doc)) == 6 * n  # query + top 5
    assert 'src="http' not in doc and "file://" not in doc  # self-contained
    # every query of the synthetic world has ground truth: each image is marked green or red
    assert len(re.findall(r'<figure class="(ok|bad)">', doc)) == 6 * n
    assert doc.count("<svg") == 2 and f"night (n={n}, " in doc


def test_report_renders_in_headless_chromium(report_run, tmp_path):
    exe = chromium()
    url = (report_run["root"] / "report.html").as_uri()
    flags = [*CHROMIUM_FLAGS, f"--user-data-dir={tmp_path / 'profile'}"]
    dom = subprocess.run(
        [exe, *flags, "--dump-dom", url], capture_output=True, text=True, timeout=120, check=True
    ).stdout
    body = re.search(r'<body data-images-ok="(\d+)" data-images="(\d+)"', dom)
    assert body is not None, dom[:500]
    n = report_run["n"]
    assert int(body.group(1)) == int(body.group(2)) == 6 * n  # every embedded JPEG decoded
    shot = tmp_path / "shot.png"
    subprocess.run(
        [exe, *flags, f"--screenshot={shot}", "--window-size=1100,800", url],
        capture_output=True,
        timeout=120,
        check=True,
    )
    assert shot.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and shot.stat().st_size > 10_000


def test_correct_by_place_or_pose():
    p = Pose.from_center([1, 0, 0, 0], [0, 0, 0])
    near, far = Pose.from_center([1, 0, 0, 0], [3, 0, 0]), Pose.from_center([1, 0, 0, 0], [30, 0, 0])
    q = ImageRecord("q.jpg", Path("q"), "night", pose=p)
    assert correct(ImageRecord("a", Path("a"), "day", pose=near), q) is True
    assert correct(ImageRecord("b", Path("b"), "day", pose=far), q) is False
    assert correct(ImageRecord("c", Path("c"), "day"), q) is None  # nothing to tell it by
    qp = ImageRecord("q", Path("q"), "winter", place=10)
    assert correct(ImageRecord("d", Path("d"), "summer", place=11), qp, tolerance=1) is True
    assert correct(ImageRecord("e", Path("e"), "summer", place=12), qp, tolerance=1) is False


def _cdf_points(svg: str) -> list[tuple[float, float]]:
    pts = re.search(r'<polyline [^>]*points="([^"]+)"', svg).group(1)
    return [tuple(map(float, p.split(","))) for p in pts.split()]


def test_error_cdf_ends_at_the_true_fraction_and_captions_are_labelled(tmp_path):
    import numpy as np

    from nightloc.runtime.formats.report import ReportRow, write_report
    from tiny_model import write_rgb

    img = write_rgb(tmp_path / "i.png", np.full((8, 8, 3), 90, np.uint8))
    gt = Pose.from_center([1, 0, 0, 0], [0, 0, 0])
    rows = []
    for k, metres in enumerate([1.0, 3.0, 50.0, None]):  # 2 of 4 queries within 10 m
        est = None if metres is None else Pose.from_center([1, 0, 0, 0], [metres, 0, 0])
        q = ImageRecord(f"night/rear/{k}_long-name.jpg", img, "night", pose=gt)
        db = ImageRecord(f"overcast-reference/rear/{k}.jpg", img, "overcast-reference", pose=gt)
        rows.append(ReportRow(q.name, img, "night", [(db, 0.8125)], est, q))
    write_report(tmp_path / "r.html", rows, "t")
    doc = (tmp_path / "r.html").read_text()
    position = doc.split("<svg")[1]
    pts = _cdf_points(position)
    h, m = 240, 36
    y0, y1 = h - m, m / 2 + 6
    assert pts[-1] == (420 - m / 2, y0 - 0.5 * (y0 - y1))  # ends at the right edge at 50 %
    assert min(y for _, y in pts) == y0 - 0.5 * (y0 - y1)  # never above the true fraction
    assert 'data-fraction="0.5000"' in position and "night (n=4, 50% within 10 m)" in position
    assert "position error (m)" in position and "queries within" in position
    # captions break between path parts, never inside a word, and the score is labelled
    assert "break-all" not in doc
    assert "overcast-<wbr>reference/<wbr>rear/<wbr>0.jpg" in doc and "score 0.812" in doc
    assert "score: the inner product" in doc
