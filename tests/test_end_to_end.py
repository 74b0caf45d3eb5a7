"""The README's main job end to end: synthesize -> fit -> export -> index -> run -> eval.

The demo's own commands (``nightloc-demo --quick``: the same steps on the smaller 96 px world,
with the demo's extra night test frames) must give a trained condition-expert model that
localizes more held-out night queries at (5 m, 10 deg) than the off-the-shelf ImageNet model
pushed through the same pipeline, and ``--condition auto`` (the model's own condition
classifier) must choose the right bins.
"""

from __future__ import annotations

import json

import pytest
from click.testing import CliRunner

from nightloc.runtime.core.results import read_results
from nightloc.train.demo import DEMO_NIGHT_MARGIN, training_pins
from nightloc.train.demo import main as demo_main

pytestmark = pytest.mark.slow


def test_demo_trained_model_beats_offtheshelf_at_night(tmp_path):
    out = tmp_path / "demo"
    r = CliRunner().invoke(demo_main, [str(out), "--quick"])
    assert r.exit_code == 0, r.output
    reports = json.loads((out / "demo.json").read_text())
    n_test = len((out / "test_queries.txt").read_text().split())
    auto = reports.pop("auto_bins")
    margin = reports.pop("night_margin")
    # trained with the AVX2 kernels whatever this machine's own (the same model on any AVX2 CPU)
    pins = training_pins()
    assert reports.pop("training_kernels") == (pins or "native")
    if pins:
        kernels = json.loads((out / "train" / "train_log.json").read_text())["kernels"]
        assert (kernels["torch_cpu_capability"], kernels["DNNL_MAX_CPU_ISA"]) == ("AVX2", "AVX2"), kernels
    n_night = reports["off-the-shelf"]["poses"]["summary"]["night-all"]["n"]
    assert n_night == 4 + 60  # 2 x 2 test frames of the quick world + the demo's 2 x 30 extra ones
    assert f"({n_test - n_night} day, {n_night} night)" in r.output
    for label, work in (("off-the-shelf", "offtheshelf"), ("trained", "train")):
        # every held-out query got an estimate, written in the benchmark's format
        assert len(read_results(out / work / "results.txt")) == n_test
        assert reports[label]["poses"]["summary"]["all"]["n"] == n_test
    night = {k: v["poses"]["summary"]["night-all"]["localized_pct"] for k, v in reports.items()}
    assert night["trained"][2] > night["off-the-shelf"][2], night
    # the margin line: measured, and the default-options guarantee not claimed for --quick
    assert margin["points"] == pytest.approx(night["trained"][2] - night["off-the-shelf"][2])
    assert margin["defaults"] is False and margin["held"] is None
    assert margin["line"] in r.output and f"+{DEMO_NIGHT_MARGIN:.0f} guarantee is for the default" in r.output
    # --condition auto: the model's own classifier (never trained on these test queries)
    # chooses the bins; at most one night query may localize worse than with the truth
    assert auto["n"] == n_test and auto["right"] >= 0.9 * n_test, auto
    assert night["trained, auto"][2] >= night["trained"][2] - 100 / n_night - 1e-6, night
    assert len(read_results(out / "train" / "results_auto.txt")) == n_test
    # the exported trained model is whitened and condition-specific (one graph per bin)
    manifest = json.loads((out / "train" / "onnx" / "manifest.json").read_text())
    assert manifest["n_specific"] == 1 and manifest["whitening"] is not None
    assert len(manifest["branches"]) == len(manifest["bins"])
