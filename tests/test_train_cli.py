"""nightloc-train follows the output rules of the other commands (issue 33): an input is
never an output, an existing output needs --overwrite, fit never writes into its data."""

from __future__ import annotations

from pathlib import Path

import pytest
from click.testing import CliRunner

from nightloc.train.cli import main as train_cli

BINS = '[bins]\nday = ["overcast-reference", "sun"]\nnight = ["night", "night-rain"]\n'


def _tree(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def _invoke(*args):
    return CliRunner().invoke(train_cli, [*map(str, args)])


def test_init_refuses_an_existing_output_or_its_own_input(tmp_path):
    bins = tmp_path / "b.toml"
    bins.write_text(BINS)
    world = tmp_path / "world"
    world.mkdir()
    (world / "robotcar_v2_train.txt").write_text("a dataset file\n")
    for out, extra, why in [
        (bins, ["--bins", bins], "is the input"),  # destroyed its own input
        (bins, ["--bins", bins, "--overwrite"], "is the input"),
        (world / "robotcar_v2_train.txt", [], "already exists (pass --overwrite"),
    ]:
        r = _invoke("init", "--n-specific", "1", *extra, "-o", out)
        assert r.exit_code == 2 and why in r.output and str(out) in r.output, r.output
        assert len(r.output.strip().splitlines()) == 1
    assert bins.read_text() == BINS and (world / "robotcar_v2_train.txt").read_text() == "a dataset file\n"


def test_init_replaces_an_existing_checkpoint_only_with_overwrite(tmp_path):
    out = tmp_path / "m.pt"
    out.write_bytes(b"an older checkpoint")
    r = _invoke("init", "-o", out)
    assert r.exit_code == 2 and "already exists (pass --overwrite to replace it)" in r.output
    assert out.read_bytes() == b"an older checkpoint"
    r = _invoke("init", "-o", out, "--overwrite")
    assert r.exit_code == 0, r.output
    assert out.read_bytes() != b"an older checkpoint"


def test_classifier_refuses_inputs_and_existing_outputs_before_any_work(tmp_path):
    ckpt, data = tmp_path / "m.pt", tmp_path / "data"
    ckpt.write_bytes(b"not read before the outputs are checked")
    data.mkdir()
    (data / "poses.csv").write_text("name,condition\n")
    other = tmp_path / "other.pt"
    other.write_bytes(b"keep")
    for out, extra, why in [
        (other, [], "already exists (pass --overwrite"),
        (ckpt, [], "already exists (pass --overwrite"),  # in place: only with --overwrite
        (data / "poses.csv", ["--overwrite"], "lies inside the input"),
    ]:
        r = _invoke("classifier", ckpt, "--data", data, "-o", out, *extra)
        assert r.exit_code == 2 and why in r.output, r.output
    assert other.read_bytes() == b"keep" and (data / "poses.csv").read_text() == "name,condition\n"
    r = _invoke("classifier", ckpt, "--data", data, "-o", ckpt, "--overwrite")  # in place: past the check
    assert r.exit_code == 2 and "corrupt or not a" in r.output, r.output


@pytest.mark.parametrize("inside", ["", "run", "sub/run"])
def test_fit_never_writes_into_its_data(tmp_path, inside):
    data = tmp_path / "world"
    (data / "sub").mkdir(parents=True)
    (data / "poses.csv").write_text("name,condition\n")
    before = _tree(data)
    out = data / inside if inside else data
    r = _invoke("fit", "--data", data, "-o", out, "--quiet")
    assert r.exit_code == 2, r.output
    how = "is the input" if not inside else "lies inside the input"
    assert f"{out} (-o/--output ([output] dir)) {how} {data} ([data] path)" in r.output, r.output
    assert _tree(data) == before and sorted(p.name for p in data.iterdir()) == ["poses.csv", "sub"]


def test_fit_never_writes_over_its_weights(tmp_path):
    run = tmp_path / "run"
    run.mkdir()
    (run / "last.pt").write_bytes(b"weights of an earlier run")
    cfg = tmp_path / "t.toml"
    cfg.write_text(f'[data]\npath = "{tmp_path / "nowhere"}"\n[model]\nweights = "{run / "last.pt"}"\n')
    r = _invoke("fit", "--config", cfg, "-o", run, "--quiet")
    assert r.exit_code == 2 and "last.pt" in r.output and "is the input" in r.output, r.output
    assert (run / "last.pt").read_bytes() == b"weights of an earlier run"


def _read_only(folder: Path, monkeypatch) -> None:
    """Make ``folder`` read-only, also for root (whom chmod does not stop): os.access says so."""
    import os

    from nightloc.runtime.core import outputs

    folder.mkdir()
    folder.chmod(0o555)
    real = os.access
    ro = folder.resolve()
    monkeypatch.setattr(
        outputs.os, "access", lambda p, m: False if Path(p) == ro and m & os.W_OK else real(p, m)
    )


def test_export_into_a_read_only_folder_fails_at_once(tmp_path, monkeypatch):
    from nightloc.export import onnx_export
    from nightloc.export.cli import main as export_cli

    ro = tmp_path / "ro"
    _read_only(ro, monkeypatch)
    ckpt = tmp_path / "m.pt"
    ckpt.write_bytes(b"checkpoint")

    def work(*a, **k):
        raise AssertionError("export started before the output was checked")

    monkeypatch.setattr(onnx_export, "export_model", work)
    try:
        r = CliRunner().invoke(export_cli, [str(ckpt), "-o", str(ro / "model")])
    finally:
        ro.chmod(0o755)
    assert r.exit_code == 2, r.output
    assert (
        r.output.strip()
        == f"Error: {ro / 'model'} (-o/--output): cannot be created: {ro.resolve()} is not writable"
    )
    inside = tmp_path / "models" / "m.pt"
    inside.parent.mkdir()
    inside.write_bytes(b"checkpoint")
    r = CliRunner().invoke(export_cli, [str(inside), "-o", str(inside.parent), "--overwrite"])
    assert r.exit_code == 2 and "contains the input" in r.output and inside.read_bytes() == b"checkpoint"


def test_fit_refuses_an_output_folder_holding_a_checkpoint_before_any_work(tmp_path):
    run = tmp_path / "run"
    run.mkdir()
    (run / "model.pt").write_bytes(b"a checkpoint of nightloc-train init")
    r = _invoke("fit", "--data", tmp_path / "nowhere", "-o", run, "--quiet")
    assert r.exit_code == 2 and len(r.output.strip().splitlines()) == 1, r.output
    assert f"{run / 'model.pt'} " in r.output and "already exists (pass --overwrite" in r.output, r.output
    assert (run / "model.pt").read_bytes() == b"a checkpoint of nightloc-train init"
    r = _invoke("fit", "--data", tmp_path / "nowhere", "-o", run, "--quiet", "--overwrite")
    assert r.exit_code == 2 and "nowhere" in r.output and "not found" in r.output, r.output  # past the check


def test_demo_never_writes_over_a_file_it_did_not_write(tmp_path, monkeypatch):
    from nightloc.train import demo

    def no_step(*a, **k):
        raise AssertionError("a demo step ran")

    monkeypatch.setattr(demo, "_step", no_step)
    out = tmp_path / "demo"
    out.mkdir()
    (out / "train.toml").write_text("# my own training config\n")
    r = CliRunner().invoke(demo.main, [str(out)])
    assert r.exit_code == 2 and len(r.output.strip().splitlines()) == 1, r.output
    assert f"Error: {out / 'train.toml'}: exists and nightloc-demo did not write it" in r.output
    assert (out / "train.toml").read_text() == "# my own training config\n"
    r = CliRunner().invoke(demo.main, [str(out), "--overwrite"])  # replaced, then the first step
    assert isinstance(r.exception, AssertionError) and demo._is_demo_config(out / "train.toml")
    r = CliRunner().invoke(demo.main, [str(out)])  # the demo's own folder: no --overwrite needed
    assert isinstance(r.exception, AssertionError), r.output


def _night_reports(trained: float, offtheshelf: float) -> dict:
    """demo.json's eval reports, reduced to the night-all (5 m, 10 deg) cells night_margin reads."""
    return {
        label: {"poses": {"summary": {"night-all": {"localized_pct": [0.0, 0.0, pct]}}}}
        for label, pct in (("trained", trained), ("off-the-shelf", offtheshelf))
    }


def test_demo_scores_72_night_queries_and_says_what_its_margin_guarantees(tmp_path, monkeypatch):
    from nightloc.train import demo

    steps = []

    def first_step(name, command, args):
        steps.append((name, args))
        raise AssertionError("stop after the first step")

    monkeypatch.setattr(demo, "_step", first_step)
    for out, extra in ((tmp_path / "d", []), (tmp_path / "q", ["--quick"])):
        r = CliRunner().invoke(demo.main, [str(out), *extra])
        assert isinstance(r.exception, AssertionError), r.output
    # the world: the default one plus 30 held-out frames per night condition (2 x 36 night test queries)
    world = str(tmp_path / "d" / "world")
    assert steps[0] == ("nightloc-synth", [world, "--seed", "0", "--extra-night-test", "30", "--overwrite"])
    assert (
        steps[1][1][1:4] == ["--seed", "0", "--quick"]
        and "max_side = 96" in (tmp_path / "q" / "train.toml").read_text()
    )
    g = demo.DEMO_NIGHT_MARGIN
    met = demo.night_margin(_night_reports(30.0 + g, 30.0), 72, True)
    assert met["held"] is True and met["points"] == pytest.approx(g)
    assert met["line"] == (
        f"trained - off-the-shelf, night-all at (5m,10deg): +{g:.1f} points (one night query is 1.4); "
        f"guaranteed on any CPU: at least +{g:.0f}"
    )
    short = demo.night_margin(_night_reports(30.0 + g - 1.4, 30.0), 72, True)
    assert short["held"] is False and "NOT MET: this install does not train as it should" in short["line"]
    other = demo.night_margin(_night_reports(30.0, 30.0), 64, False)  # --quick or other options
    assert other["held"] is None and "guarantee is for the default options only" in other["line"]


def test_demo_trains_with_the_avx2_kernels_of_torch_onednn_and_numpy(tmp_path, monkeypatch):
    """The demo's training step runs in a process of its own with torch's, oneDNN's and numpy's
    kernels held at AVX2, whatever ATEN_CPU_CAPABILITY says (the same trained model on any
    AVX2 CPU); --native-kernels trains in-process with the CPU's own."""
    import os
    import subprocess
    import sys

    from nightloc.train import demo

    pins = demo.training_pins()
    if not pins:
        pytest.skip("this CPU has no AVX2: the demo trains with its own kernels")
    assert {k: pins[k] for k in demo.DEMO_KERNELS} == demo.DEMO_KERNELS
    probe = (
        "import torch; from numpy._core._multiarray_umath import __cpu_features__ as f; "
        "print(torch.backends.cpu.get_cpu_capability(), f.get('AVX2'), f.get('X86_V4'))"
    )
    env = {**os.environ, "ATEN_CPU_CAPABILITY": "default", **pins}
    got = subprocess.run([sys.executable, "-c", probe], env=env, capture_output=True, text=True, check=True)
    assert got.stdout.split() == ["AVX2", "True", "False"], got.stdout + got.stderr

    calls = []

    def step(name, command, args):
        calls.append(("in-process", args[0]))
        if args[0] == "fit":
            raise AssertionError("stop at fit")

    def pinned(name, module, args, env_pins):
        calls.append(("pinned", args[0], env_pins))
        raise AssertionError("stop at fit")

    monkeypatch.setattr(demo, "_step", step)
    monkeypatch.setattr(demo, "_pinned_step", pinned)
    r = CliRunner().invoke(demo.main, [str(tmp_path / "a")])
    assert isinstance(r.exception, AssertionError) and calls[-1] == ("pinned", "fit", pins), calls
    r = CliRunner().invoke(demo.main, [str(tmp_path / "b"), "--native-kernels"])
    assert isinstance(r.exception, AssertionError) and calls[-1] == ("in-process", "fit"), calls
