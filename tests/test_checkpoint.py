"""model.pt: atomic round trip, weights_only loading, refusal of pickled code and foreign files."""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest
import torch
from click.testing import CliRunner

from nightloc.runtime.core.conditions import BinTable
from nightloc.runtime.core.errors import NightlocError
from nightloc.train.checkpoint import load_checkpoint, read_checkpoint, save_checkpoint
from nightloc.train.cli import main as train_cli
from nightloc.train.model import build_model

torch.set_num_threads(2)

BINS = BinTable.from_mapping({"day": ["overcast-reference", "sun"], "night": ["night", "night-rain"]})


class _Payload:
    """An object whose unpickling would run a shell command."""

    def __reduce__(self):
        return (os.system, ("touch PWNED_BY_CHECKPOINT",))


def test_round_trip_keeps_weights_config_and_whitening(tmp_path) -> None:
    model = build_model("efficientnet_lite0", 1, BINS).eval()
    with torch.no_grad():
        model.gem.p.fill_(2.5)
        model.specific[1].block0._conv_stem.weight.mul_(1.1)
    rng = np.random.default_rng(0)
    white = {
        "mean": rng.normal(size=1280).astype(np.float32),
        "proj": rng.normal(size=(64, 1280)).astype(np.float32),
    }
    path = save_checkpoint(tmp_path / "model.pt", model, {"max_side": 512, "scales": [1.0, 0.5]}, white)
    assert [p.name for p in tmp_path.iterdir()] == ["model.pt"]  # no temporary left behind
    raw = torch.load(path, weights_only=True)
    assert raw["format"] == "nightloc-checkpoint" and raw["format_version"] == 1
    assert isinstance(raw["config"], str)
    loaded, cfg, w = load_checkpoint(path)
    assert cfg["arch"] == "efficientnet_lite0" and cfg["n_specific"] == 1 and cfg["max_side"] == 512
    assert cfg["scales"] == [1.0, 0.5] and cfg["gem_p"] == pytest.approx(2.5)
    assert list(cfg["bins"]) == ["day", "night"] and loaded.bins == BINS
    for k in ("train", "pretrained", "nightloc_version", "created"):
        assert k in cfg
    np.testing.assert_array_equal(w["proj"], white["proj"])
    x, idx = torch.rand(2, 3, 64, 64), torch.tensor([1, 0])
    with torch.no_grad():
        torch.testing.assert_close(loaded(x, idx), model(x, idx), rtol=0, atol=0)


def test_crafted_pickle_is_refused_without_running_it(tmp_path, monkeypatch) -> None:
    monkeypatch.chdir(tmp_path)
    evil = tmp_path / "evil.pt"
    good = build_model("efficientnet_lite0", 0, BINS)
    save_checkpoint(evil, good, {})
    raw = torch.load(evil, weights_only=True)
    raw["config"] = _Payload()  # a real checkpoint with one field swapped for code
    torch.save(raw, evil)
    with pytest.raises(NightlocError, match="evil.pt: refusing to load.*pickled code"):
        load_checkpoint(evil)
    assert not (tmp_path / "PWNED_BY_CHECKPOINT").exists()


@pytest.mark.parametrize(
    "kind,match",
    [
        ("missing", "not found"),
        ("corrupt", "corrupt"),
        ("truncated", "corrupt"),
        ("state_dict", "not a nightloc checkpoint.*bare state_dict"),
        ("foreign", "not a nightloc checkpoint"),
        ("version", "format_version"),
        ("mismatch", "does not match its config"),
    ],
)
def test_bad_files_give_one_clear_error_naming_the_file(tmp_path, kind: str, match: str) -> None:
    path = tmp_path / f"{kind}.pt"
    model = build_model("efficientnet_lite0", 0, BINS, pretrained=False)
    if kind == "corrupt":
        path.write_bytes(os.urandom(4096))
    elif kind == "truncated":
        save_checkpoint(path, model, {})
        path.write_bytes(path.read_bytes()[:5000])
    elif kind == "state_dict":
        torch.save(model.state_dict(), path)
    elif kind == "foreign":
        torch.save({"epoch": 3, "weights": torch.zeros(2)}, path)
    elif kind in ("version", "mismatch"):
        save_checkpoint(path, model, {})
        raw = torch.load(path, weights_only=True)
        if kind == "version":
            raw["format_version"] = 99
        else:
            cfg = json.loads(raw["config"])
            cfg["n_specific"] = 2
            raw["config"] = json.dumps(cfg)
        torch.save(raw, path)
    with pytest.raises(NightlocError, match=match) as e:
        load_checkpoint(path)
    assert str(path) in str(e.value) and "\n" not in str(e.value)


def test_init_cli_writes_a_loadable_checkpoint(tmp_path) -> None:
    bins = tmp_path / "bins.toml"
    bins.write_text('[bins]\nday = ["overcast-reference", "sun"]\nnight = ["night", "night-rain"]\n')
    out = tmp_path / "model.pt"
    args = [
        "init",
        "--arch",
        "efficientnet_lite0",
        "--n-specific",
        "1",
        "--bins",
        str(bins),
        "--max-side",
        "640",
        "--scales",
        "1,0.5",
        "-o",
        str(out),
    ]
    res = CliRunner().invoke(train_cli, args)
    assert res.exit_code == 0, res.output
    model, cfg, white = load_checkpoint(out)
    assert white is None and cfg["max_side"] == 640 and cfg["scales"] == [1.0, 0.5]
    assert model.bins.names == ("day", "night") and cfg["train"] is None
    assert read_checkpoint(out)["state_dict"]["gem.p"].item() == 3.0


def test_init_cli_bad_weights_is_a_one_line_error(tmp_path) -> None:
    bad = tmp_path / "w.pth"
    bad.write_bytes(b"not torch")
    out = tmp_path / "model.pt"
    res = CliRunner().invoke(train_cli, ["init", "--arch", "resnet50", "--weights", str(bad), "-o", str(out)])
    assert res.exit_code == 2
    assert res.output.strip().startswith("Error:") and "w.pth" in res.output
    assert not out.exists()


def test_init_resnet50_without_weights_names_weights_and_writes_nothing(tmp_path) -> None:
    out = tmp_path / "x.pt"
    res = CliRunner().invoke(train_cli, ["init", "--arch", "resnet50", "-o", str(out)])
    assert res.exit_code != 0 and "--weights" in res.output and "--random-init" in res.output
    assert "Traceback" not in res.output and not out.exists()
    both = [
        "init",
        "--arch",
        "resnet50",
        "--random-init",
        "--weights",
        str(tmp_path / "w.pth"),
        "-o",
        str(out),
    ]
    res = CliRunner().invoke(train_cli, both)
    assert res.exit_code != 0 and "exclude each other" in res.output and not out.exists()


def test_init_random_init_records_pretrained_false(tmp_path) -> None:
    out = tmp_path / "x.pt"
    args = [
        "init",
        "--arch",
        "resnet50",
        "--random-init",
        "--bins",
        str(_bins_file(tmp_path)),
        "-o",
        str(out),
    ]
    res = CliRunner().invoke(train_cli, args)
    assert res.exit_code == 0, res.output
    assert "(random init)" in res.output
    cfg = read_checkpoint(out)["config"]
    assert cfg["arch"] == "resnet50" and cfg["pretrained"] is False and cfg["recipe"] is None


def _bins_file(tmp_path) -> Path:
    p = tmp_path / "bins.toml"
    p.write_text('[bins]\nall = ["overcast-reference", "night"]\n')
    return p
