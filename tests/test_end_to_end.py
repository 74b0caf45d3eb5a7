"""The README's main job end to end: synthesize -> fit -> export -> index -> run -> eval.

The trained condition-expert model must localize more held-out night queries at
(5 m, 10 deg) than the off-the-shelf ImageNet model pushed through the same pipeline, and
``--condition auto`` (the model's own condition classifier) must choose the right bins.
"""

from __future__ import annotations

import json

import pytest
from click.testing import CliRunner

from nightloc.runtime.core.results import read_results
from nightloc.train.demo import main as demo_main

pytestmark = pytest.mark.slow


def test_demo_trained_model_beats_offtheshelf_at_night(tmp_path):
    out = tmp_path / "demo"
    r = CliRunner().invoke(demo_main, [str(out)])
    assert r.exit_code == 0, r.output
    reports = json.loads((out / "demo.json").read_text())
    n_test = len((out / "test_queries.txt").read_text().split())
    for label, work in (("off-the-shelf", "offtheshelf"), ("trained", "train")):
        # every held-out query got an estimate, written in the benchmark's format
        assert len(read_results(out / work / "results.txt")) == n_test
        assert reports[label]["poses"]["summary"]["all"]["n"] == n_test
    auto = reports.pop("auto_bins")
    night = {k: v["poses"]["summary"]["night-all"]["localized_pct"] for k, v in reports.items()}
    assert night["trained"][2] > night["off-the-shelf"][2], night
    # --condition auto: the model's own classifier (never trained on these test queries)
    # chooses the bins; at most one night query (of 12) may localize worse than with the truth
    assert auto["n"] == n_test and auto["right"] >= 0.9 * n_test, auto
    assert night["trained, auto"][2] >= night["trained"][2] - 100 / 12 - 1e-6, night
    assert len(read_results(out / "train" / "results_auto.txt")) == n_test
    # the exported trained model is whitened and condition-specific (one graph per bin)
    manifest = json.loads((out / "train" / "onnx" / "manifest.json").read_text())
    assert manifest["n_specific"] == 1 and manifest["whitening"] is not None
    assert len(manifest["branches"]) == len(manifest["bins"])
