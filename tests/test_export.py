"""Export: onnxruntime matches torch, one graph per bin, verified manifest, int8, bad input."""

from __future__ import annotations

import collections
import json

import cv2
import numpy as np
import onnx
import pytest
import torch
from click.testing import CliRunner

from conftest import graph_cosines
from nightloc.export.cli import main as export_cli
from nightloc.export.onnx_export import DescriptorGraph, cosine, export_graph, export_model, session
from nightloc.export.quantize import load_calibration
from nightloc.runtime.cli.index import cli as index_cli
from nightloc.runtime.cli.run import cli as run_cli
from nightloc.runtime.core.conditions import BinTable
from nightloc.runtime.core.errors import FormatError, MismatchError, NightlocError
from nightloc.runtime.describe.describer import Describer
from nightloc.runtime.describe.manifest import load_manifest
from nightloc.runtime.imaging.images import read_image
from nightloc.runtime.imaging.preprocess import l2n, power_mean, resize_max_side, scale_sides, to_input
from nightloc.runtime.index import load_index
from nightloc.train.checkpoint import save_checkpoint
from nightloc.train.model import build_model
from tiny_model import make_db_folder, make_images, make_tiny_model, noisy, write_rgb

torch.set_num_threads(2)

BINS = BinTable.from_mapping({"day": ["overcast-reference", "sun"], "night": ["night", "night-rain"]})
SIZES = [(64, 64), (96, 80)]  # 80 -> 5 at the last stride-2 conv: odd "same" padding


def _perturb(module: torch.nn.Module, seed: int) -> None:
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in module.parameters():
            p.mul_(1 + 0.1 * torch.randn(p.shape, generator=g))


def _whitening(dim: int, out: int, seed: int = 0) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    return {
        "mean": rng.normal(0, 0.01, dim).astype(np.float32),
        "proj": rng.normal(0, 1, (out, dim)).astype(np.float32),
    }


@pytest.mark.parametrize("arch", ["efficientnet_lite0", "resnet50"])
@pytest.mark.parametrize("n_specific", [0, 2, 4])
def test_onnxruntime_matches_torch(tmp_path, arch: str, n_specific: int) -> None:
    torch.manual_seed(n_specific)
    model = build_model(arch, n_specific, BINS, pretrained=arch == "efficientnet_lite0").eval()
    if n_specific:
        _perturb(model.specific[1], 1)  # the exported bin differs from the other one
    white = _whitening(model.out_dim, 64) if n_specific == 2 else None
    graph = DescriptorGraph(model.branch("night"), white).eval()
    path = export_graph(graph, tmp_path / "night.onnx")
    ops = collections.Counter(n.op_type for n in onnx.load(str(path)).graph.node)
    assert not {"Dropout", "BatchNormalization", "Resize"} & set(ops)
    assert ops["MatMul"] + ops["Gemm"] == (1 if white else 0)  # whitening = one matrix product
    sess = session(path)
    rng = np.random.default_rng(1)
    for h, w in SIZES:
        x = rng.random((2, 3, h, w), dtype=np.float32)
        desc, pooled = sess.run(["descriptor", "pooled"], {"image": x})
        with torch.no_grad():
            ref = model(torch.from_numpy(x), torch.full((2,), BINS.index_of("night")))
        assert cosine(pooled, ref.numpy()).min() >= 0.99999
        assert pooled.shape == (2, model.out_dim)
        if white:
            expected = l2n((pooled - white["mean"]) @ white["proj"].T)
            assert desc.shape == (2, 64) and cosine(desc, expected).min() >= 0.99999
        else:
            np.testing.assert_array_equal(desc, pooled)


def _checkpoint(
    tmp_path, n_specific: int = 1, white: bool = True, max_side: int = 96, recipe: str | None = None
):
    model = build_model("efficientnet_lite0", n_specific, BINS).eval()
    if n_specific:
        _perturb(model.specific[1], 3)
    with torch.no_grad():
        model.gem.p.fill_(2.7)
    w = _whitening(1280, 128) if white else None
    path = tmp_path / "model.pt"
    save_checkpoint(path, model, {"max_side": max_side, "scales": [1.0, 0.7071, 0.5], "recipe": recipe}, w)
    return path, model, w


def _street_like(seed: int, h: int = 90, w: int = 120) -> np.ndarray:
    """A structured RGB image (gradients, rectangles, lines) rather than pure noise."""
    rng = np.random.default_rng(seed)
    img = np.zeros((h, w, 3), np.uint8)
    img[:] = np.linspace(30, 200, w, dtype=np.uint8)[None, :, None]
    for _ in range(12):
        x0, y0 = int(rng.integers(0, w - 10)), int(rng.integers(0, h - 10))
        color = tuple(int(c) for c in rng.integers(0, 255, 3))
        x1, y1 = x0 + int(rng.integers(5, 40)), y0 + int(rng.integers(5, 40))
        cv2.rectangle(img, (x0, y0), (x1, y1), color, -1)
    cv2.line(img, (0, h - 1), (w // 2, h // 2), (250, 250, 250), 2)
    return img


def test_export_writes_one_verified_graph_per_bin(tmp_path) -> None:
    ckpt, model, white = _checkpoint(tmp_path, recipe="cpu-efficientnet")
    out = tmp_path / "model"
    m = export_model(ckpt, out)
    names = sorted(p.name for p in out.iterdir())
    assert names == [
        "_shared.onnx.data",
        "day.onnx",
        "day.onnx.data",
        "manifest.json",
        "night.onnx",
        "night.onnx.data",
        "whitening.npz",
    ]
    assert m.branches["night"].data == ["_shared.onnx.data", "night.onnx.data"]
    assert set(m.data_files) == {"_shared.onnx.data", "day.onnx.data", "night.onnx.data"}
    loaded = load_manifest(out, verify=True)
    assert loaded == m
    assert m.bins == BINS.to_dict() and m.bin_for("night-rain") == "night" and m.multiscale == "runs"
    assert m.descriptor_dim == 128 and m.pooled_dim == 1280 and m.whitening["dim"] == 128
    assert m.gem_p == pytest.approx(2.7) and m.max_side == 96 and m.opset == 17
    assert m.source_checkpoint["sha256"] and "multiscale_note" in m.extra
    assert m.recipe == "cpu-efficientnet"  # the named training recipe the checkpoint came from
    # torch vs onnxruntime, measured on each branch graph as written, is in the manifest
    check = json.loads((out / "manifest.json").read_text())["extra"]["export_check"]
    assert check["inputs"] == [[2, 3, 80, 112], [1, 3, 77, 101]]
    assert set(check["branches"]) == set(BINS.names)
    for parity in check["branches"].values():
        assert 0.9999 <= parity["min_cosine"] <= 1.0 + 1e-6 and 0.0 <= parity["max_abs"] < 1e-3
    assert m.branches["day"].sha256 != m.branches["night"].sha256
    for b in BINS.names:
        onnx.checker.check_model(str(out / m.branches[b].file))
    npz = np.load(out / "whitening.npz")
    np.testing.assert_array_equal(npz["proj"], white["proj"])
    # the runtime recipe (separate runs per scale, power mean, whitening, L2) equals torch
    img = _street_like(0)
    for b in BINS.names:
        sess = session(out / m.branches[b].file)
        pooled, ref = [], []
        for side in scale_sides(m.max_side, m.scales):
            x = to_input(resize_max_side(img, side))
            pooled.append(sess.run(["pooled"], {"image": x})[0])
            with torch.no_grad():
                ref.append(model(torch.from_numpy(x), torch.tensor([BINS.index_of(b)])).numpy())
        got = l2n((power_mean(pooled, m.gem_p) - npz["mean"]) @ npz["proj"].T)
        expected = l2n((power_mean(ref, 2.7) - white["mean"]) @ white["proj"].T)
        assert cosine(got, expected).min() >= 0.99999
    # a tampered graph or weights file is caught by the manifest hashes, a missing one named
    with open(out / "_shared.onnx.data", "r+b") as f:
        f.seek(4096)
        f.write(b"\1\2\3\4")
    with pytest.raises(MismatchError, match=r"_shared\.onnx\.data: weights: sha256"):
        load_manifest(out)
    (out / "_shared.onnx.data").unlink()
    with pytest.raises(
        FormatError, match=r"_shared\.onnx\.data: weights: file named in manifest.json is missing"
    ):
        load_manifest(out)
    with open(out / "night.onnx", "ab") as f:
        f.write(b"\0")
    with pytest.raises(MismatchError, match="night.onnx"):
        load_manifest(out)


def _tree_bytes(folder) -> dict[str, int]:
    return {p.name: p.stat().st_size for p in folder.iterdir()}


def test_shared_blocks_are_stored_once(tmp_path) -> None:
    """N_S=1 with distinct specific blocks: one copy of the shared blocks plus each bin's own
    blocks; N_S=0: the network once whatever N_c; --self-contained: one full network per graph."""
    ckpt, _, _ = _checkpoint(tmp_path, n_specific=1)
    res = CliRunner().invoke(export_cli, [str(ckpt), "-o", str(tmp_path / "full"), "--self-contained"])
    assert res.exit_code == 0, res.output
    export_model(ckpt, tmp_path / "shared")
    full_b, shared_b = _tree_bytes(tmp_path / "full"), _tree_bytes(tmp_path / "shared")
    assert sorted(full_b) == ["day.onnx", "manifest.json", "night.onnx", "whitening.npz"]
    network = full_b["night.onnx"]
    # own blocks of N_S=1 (the stem + first block) are under 2 % of the network
    assert 0 < shared_b["night.onnx.data"] < 0.02 * network
    assert shared_b["_shared.onnx.data"] < network
    graphs = shared_b["day.onnx"] + shared_b["night.onnx"]
    assert sum(shared_b.values()) - shared_b["whitening.npz"] < 1.05 * network + graphs
    assert sum(full_b.values()) > 1.9 * network
    # both layouts give the same descriptors
    x = np.random.default_rng(0).random((1, 3, 64, 80), dtype=np.float32)
    for b in BINS.names:
        a, c = (
            session(tmp_path / d / f"{b}.onnx").run(["descriptor"], {"image": x})[0]
            for d in ("full", "shared")
        )
        np.testing.assert_array_equal(a, c)
    # N_S=0: every graph reads the one shared file
    (tmp_path / "ns0").mkdir()
    ckpt0, _, _ = _checkpoint(tmp_path / "ns0", n_specific=0)
    m0 = export_model(ckpt0, tmp_path / "ns0" / "model")
    assert [br.data for br in m0.branches.values()] == [["_shared.onnx.data"]] * 2
    assert list(m0.data_files) == ["_shared.onnx.data"]
    ns0 = _tree_bytes(tmp_path / "ns0" / "model")
    assert ns0["_shared.onnx.data"] + ns0["day.onnx"] < 1.02 * network


def _calibration_folder(folder, seeds, broken: bool = False):
    folder.mkdir(parents=True)
    for i in seeds:
        cv2.imwrite(str(folder / f"{i}.png"), _street_like(i)[:, :, ::-1])
    if broken:
        (folder / "broken.jpg").write_bytes(b"\xff\xd8 not really a jpeg")
    return folder


@pytest.fixture(scope="module")
def int8_export(tmp_path_factory):
    """nightloc-export --int8 of an ImageNet EfficientNet-Lite0 (N_S=0, 64 px, scales 1, 0.7071,
    0.5), calibrated on 6 street-like images (the 5th held out) and one broken file."""
    tmp = tmp_path_factory.mktemp("int8")
    ckpt, _, _ = _checkpoint(tmp, n_specific=0, white=False, max_side=64)
    calib = _calibration_folder(tmp / "calib", range(6), broken=True)
    out = tmp / "model"
    res = CliRunner().invoke(export_cli, [str(ckpt), "-o", str(out), "--int8", "--calibration", str(calib)])
    assert res.exit_code == 0, res.output
    return {"ckpt": ckpt, "calib": calib, "dir": out, "output": res.output}


def _int8_vs_fp32(model_dir, br, images, side: int) -> list[float]:
    """Cosine of the int8 graph's descriptor to the fp32 graph's, run by onnxruntime, per image."""
    inputs = [to_input(resize_max_side(img, side)) for img in images]
    return graph_cosines(model_dir / br.file, model_dir / br.int8_file, inputs).tolist()


def test_int8_graphs_agree_with_fp32_on_held_out_images(int8_export) -> None:
    out, res = int8_export["dir"], int8_export["output"]
    assert "int8 cosine to fp32 on held-out images" in res and "broken.jpg" in res
    m = load_manifest(out)
    assert m.extra["int8"]["held_out_images"] == 1 and len(m.extra["int8"]["skipped"]) == 1
    assert m.extra["int8"]["cosine_on"] == "held-out images"
    assert m.extra["int8"]["bias_correction"] == "analytic"  # the default
    assert m.extra["int8"]["weight_rounding"] == "nearest"  # the default
    assert m.extra["int8"]["fp32_first"] == 0  # the default
    fresh = [_street_like(100 + i) for i in range(8)]  # seen neither by calibration nor the hold-out
    for b in BINS.names:
        br = m.branches[b]
        assert br.int8_file == f"{b}.int8.onnx"
        ops = {n.op_type for n in onnx.load(str(out / br.int8_file)).graph.node}
        assert {"QuantizeLinear", "DequantizeLinear"} <= ops
        # the manifest's number is the cosine on the held-out calibration image (the 5th, 4.png)
        (held,) = _int8_vs_fp32(out, br, [_street_like(4)], m.max_side)
        assert br.int8_cosine == pytest.approx(held, abs=1e-5)
        # on images the quantiser never saw, the int8 graph stays close to fp32, near that number
        cos = _int8_vs_fp32(out, br, fresh, m.max_side)
        assert min(cos) > 0.97 and np.mean(cos) == pytest.approx(br.int8_cosine, abs=0.02)
        assert max(cos) < 0.99999  # and it is a different (quantised) graph, not a copy of fp32


def test_int8_weight_rounding_gptq_is_recorded_and_no_worse(int8_export, tmp_path) -> None:
    """--int8-weight-rounding gptq: the manifest says so, same nodes, held-out cosine closer to fp32."""
    out = tmp_path / "model"
    args = [str(int8_export["ckpt"]), "-o", str(out), "--int8", "--calibration", str(int8_export["calib"])]
    res = CliRunner().invoke(export_cli, [*args, "--int8-weight-rounding", "gptq"])
    assert res.exit_code == 0, res.output
    m, plain = load_manifest(out), load_manifest(int8_export["dir"])
    assert m.extra["int8"]["weight_rounding"] == "gptq"
    for b in BINS.names:
        a, g = (
            onnx.load(str(d / mm.branches[b].int8_file)) for d, mm in ((int8_export["dir"], plain), (out, m))
        )
        assert [n.op_type for n in a.graph.node] == [n.op_type for n in g.graph.node]
        assert a.SerializeToString() != g.SerializeToString()  # some weights rounded otherwise
        # measured 0.9972 against 0.9940 (nearest rounding + analytic bias correction both)
        assert m.branches[b].int8_cosine > plain.branches[b].int8_cosine


def test_int8_fp32_first_keeps_the_stem_in_float(int8_export, tmp_path) -> None:
    """--int8-fp32-first 3: the manifest says so and the first 3 Convs keep float weights."""
    out = tmp_path / "model"
    args = [str(int8_export["ckpt"]), "-o", str(out), "--int8", "--calibration", str(int8_export["calib"])]
    res = CliRunner().invoke(export_cli, [*args, "--int8-fp32-first", "3"])
    assert res.exit_code == 0, res.output
    m = load_manifest(out)
    assert m.extra["int8"]["fp32_first"] == 3
    for b in BINS.names:
        g = onnx.load(str(out / m.branches[b].int8_file))
        inits = {t.name for t in g.graph.initializer}
        float_w = [n.input[1] in inits for n in g.graph.node if n.op_type == "Conv"]
        assert float_w[:4] == [True, True, True, False] and not any(float_w[3:])


def test_int8_precision_through_index_and_run(int8_export, tmp_path) -> None:
    """nightloc-index / nightloc-run --precision int8 on the int8 export; mixing is refused."""
    model = int8_export["dir"]
    images = [_street_like(200 + i) for i in range(8)]
    db = make_db_folder(tmp_path / "data", images)
    for i in range(4):
        write_rgb(tmp_path / "q" / f"{i:03d}.png", noisy(images[i], sigma=6, seed=i))
    runner = CliRunner()

    def index(out, *extra):
        args = ["--model", str(model), "--db", str(db), "-o", str(out), "--threads", "1", "-q", *extra]
        return runner.invoke(index_cli, args)

    def run(idx, out, *extra):
        args = [str(tmp_path / "q"), "--condition", "night", "--model", str(model), "--index", str(idx)]
        return runner.invoke(run_cli, [*args, "-o", str(out), "--threads", "1", "-q", *extra])

    r = index(tmp_path / "idx8", "--precision", "int8")
    assert r.exit_code == 0, r.output
    assert "indexed 8 images (0 skipped" in r.output
    assert json.loads((tmp_path / "idx8" / "index.json").read_text())["precision"] == "int8"
    # the index holds the int8 graphs' descriptors (which differ from the fp32 ones)
    ix = load_index(tmp_path / "idx8", model, precision="int8")
    img0 = read_image(db / "db" / "000.png")
    v8 = Describer(model, precision="int8", threads=1).describe(img0, "overcast-reference")
    v32 = Describer(model, threads=1).describe(img0, "overcast-reference")
    stored = np.asarray(ix.hnsw.get_items([0]), dtype=np.float32)
    assert cosine(stored, v8[None])[0] > 0.99999 and cosine(v8[None], v32[None])[0] < 0.9999
    # end to end at int8: every query finds its database image and its pose
    r = run(tmp_path / "idx8", tmp_path / "r8.txt", "--precision", "int8")
    assert r.exit_code == 0, r.output
    assert "localized 4/4 images (0 failed" in r.output
    rows = [json.loads(x) for x in (tmp_path / "r8.jsonl").read_text().splitlines()]
    assert [x["topk_names"][0] for x in rows] == [f"db/{i:03d}.png" for i in range(4)]
    # an int8 index queried with fp32 graphs, and an fp32 index with int8 graphs: refused, nothing written
    r = run(tmp_path / "idx8", tmp_path / "mixed.txt", "--precision", "fp32")
    assert r.exit_code == 2, r.output
    assert "holds int8 descriptors but the queries would be described with the fp32 graphs" in r.output
    assert "pass --precision int8" in r.output
    assert index(tmp_path / "idx32").exit_code == 0
    assert json.loads((tmp_path / "idx32" / "index.json").read_text())["precision"] == "fp32"
    r = run(tmp_path / "idx32", tmp_path / "mixed.txt", "--precision", "int8")
    assert r.exit_code == 2 and "holds fp32 descriptors" in r.output and "pass --precision fp32" in r.output
    assert not (tmp_path / "mixed.txt").exists() and not (tmp_path / "mixed.jsonl").exists()


def test_int8_precision_needs_int8_graphs(tmp_path) -> None:
    model = make_tiny_model(tmp_path / "model")  # fp32 graphs only
    db = make_db_folder(tmp_path / "data", make_images(3))
    args = ["--model", str(model), "--db", str(db), "-o", str(tmp_path / "idx"), "--precision", "int8", "-q"]
    r = CliRunner().invoke(index_cli, args)
    assert r.exit_code == 2 and "no int8 graph for bin(s)" in r.output and "Traceback" not in r.output
    assert not (tmp_path / "idx").exists()


def test_calibration_errors_write_nothing(int8_export, tmp_path) -> None:
    ckpt = int8_export["ckpt"]
    bad = tmp_path / "unreadable"
    bad.mkdir()
    (bad / "a.jpg").write_bytes(b"\xff\xd8 not really a jpeg")
    (bad / "b.png").write_bytes(b"")
    empty = tmp_path / "empty"
    empty.mkdir()
    for folder, problem in (
        (tmp_path / "missing", "calibration folder not found"),
        (bad, "no readable calibration images"),
        (empty, "no readable calibration images"),
    ):
        with pytest.raises(NightlocError, match=problem):
            load_calibration(folder, 64, [1.0])
        out = tmp_path / f"model-{folder.name}"
        res = CliRunner().invoke(
            export_cli, [str(ckpt), "-o", str(out), "--int8", "--calibration", str(folder)]
        )
        assert res.exit_code == 2, res.output
        assert f"Error: {folder}: {problem}" in res.output and "Traceback" not in res.output
        assert not out.exists()
    res = CliRunner().invoke(
        export_cli, [str(ckpt), "-o", str(tmp_path / "m"), "--int8", "--calibration", str(bad)]
    )
    assert "a.jpg" in res.output and "b.png" in res.output  # each unreadable file is named


def test_fewer_than_five_calibration_images_check_on_calibration(int8_export, tmp_path) -> None:
    """No image is held out: the cosine is that of the first calibration input, and the
    manifest and the CLI say it was measured on calibration images."""
    folder = _calibration_folder(tmp_path / "calib", range(3))
    calib = load_calibration(folder, 64, [1.0, 0.5])
    assert len(calib.calibrate) == 3 * 2 and len(calib.held_out) == 1
    assert calib.held_out[0] is calib.calibrate[0]  # image 0 at scale 1
    np.testing.assert_array_equal(calib.held_out[0], to_input(resize_max_side(_street_like(0), 64)))
    assert calib.cosine_on.startswith("calibration images")
    full = load_calibration(int8_export["calib"], 64, [1.0, 0.5])  # 6 images: the 5th held out
    assert full.cosine_on == "held-out images" and len(full.held_out) == 1
    np.testing.assert_array_equal(full.held_out[0], to_input(resize_max_side(_street_like(4), 64)))
    out = tmp_path / "model"
    res = CliRunner().invoke(
        export_cli, [str(int8_export["ckpt"]), "-o", str(out), "--int8", "--calibration", str(folder)]
    )
    assert res.exit_code == 0, res.output
    assert "int8 cosine to fp32 on calibration images (too few images to hold one out)" in res.output
    m = load_manifest(out)
    assert m.extra["int8"]["cosine_on"] == calib.cosine_on and m.extra["int8"]["held_out_images"] == 1
    assert m.extra["int8"]["calibration_inputs"] == 3 * len(m.scales)
    for br in m.branches.values():
        (first,) = _int8_vs_fp32(out, br, [_street_like(0)], m.max_side)
        assert br.int8_cosine == pytest.approx(first, abs=1e-5)


@pytest.mark.parametrize("kind", ["missing", "corrupt", "foreign"])
def test_bad_checkpoint_is_one_line_error_and_writes_nothing(tmp_path, kind: str) -> None:
    ckpt = tmp_path / "model.pt"
    if kind == "corrupt":
        ckpt.write_bytes(b"PK\x03\x04 this is not a checkpoint")
    elif kind == "foreign":
        torch.save({"model": {"w": torch.zeros(3)}, "epoch": 1}, ckpt)
    out = tmp_path / "model_dir"
    res = CliRunner().invoke(export_cli, [str(ckpt), "-o", str(out)])
    assert res.exit_code == 2
    lines = res.output.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("Error:") and "model.pt" in lines[0]
    assert sorted(p.name for p in tmp_path.iterdir()) == ([] if kind == "missing" else ["model.pt"])


def test_existing_output_needs_overwrite(tmp_path) -> None:
    ckpt, _, _ = _checkpoint(tmp_path, n_specific=0, white=False)
    out = tmp_path / "model"
    out.mkdir()
    (out / "keep.txt").write_text("x")
    res = CliRunner().invoke(export_cli, [str(ckpt), "-o", str(out)])
    assert res.exit_code == 2 and "--overwrite" in res.output
    res = CliRunner().invoke(export_cli, [str(ckpt), "-o", str(out), "--int8", "--overwrite"])
    assert res.exit_code == 2 and "--calibration" in res.output
    assert (out / "keep.txt").exists()
    res = CliRunner().invoke(export_cli, [str(ckpt), "-o", str(out), "--overwrite"])
    assert res.exit_code == 0, res.output
    assert not (out / "keep.txt").exists() and load_manifest(out).n_specific == 0


def test_deployed_recipe_is_the_checkpoints_unless_overridden(tmp_path) -> None:
    """A checkpoint carries its test recipe; nightloc-export --max-side/--scales overrides it."""
    model = build_model("efficientnet_lite0", 0, BINS).eval()
    ckpt = tmp_path / "model.pt"  # trained and described at 160 px (e.g. the demo's recipe)
    save_checkpoint(ckpt, model, {"max_side": 160, "scales": [1.0, 0.7071], "train_max_side": 160})
    m = export_model(ckpt, tmp_path / "default")
    assert (m.max_side, m.scales) == (160, [1.0, 0.7071]) and m.extra["train_max_side"] == 160
    args = [str(ckpt), "-o", str(tmp_path / "paper"), "--max-side", "1024", "--scales", "1,0.7071,0.5"]
    res = CliRunner().invoke(export_cli, args)
    assert res.exit_code == 0, res.output
    m = load_manifest(tmp_path / "paper")
    assert (m.max_side, m.scales) == (1024, [1.0, 0.7071, 0.5])
    assert "1024 px at scales 1, 0.7071, 0.5" in res.output
    assert m.extra["checkpoint_recipe"] == {"max_side": 160, "scales": [1.0, 0.7071]}
    res = CliRunner().invoke(export_cli, [str(ckpt), "-o", str(tmp_path / "bad"), "--scales", "1,x"])
    assert res.exit_code == 2 and "'--scales'" in res.output and not (tmp_path / "bad").exists()


def test_non_finite_weights_or_parity_or_recipe_are_refused(tmp_path, monkeypatch) -> None:
    """A NaN weight would export (min cosine nan) and then skip every query as non-finite."""
    from nightloc.export import onnx_export

    model = build_model("efficientnet_lite0", 0, BINS).eval()
    name, weight = next((n, p) for n, p in model.named_parameters() if p.ndim == 4)
    with torch.no_grad():
        weight.view(-1)[7] = float("nan")
    ckpt, out = tmp_path / "model.pt", tmp_path / "m"
    save_checkpoint(ckpt, model, {"max_side": 64, "scales": [1.0]})
    res = CliRunner().invoke(export_cli, [str(ckpt), "-o", str(out)])
    assert res.exit_code == 2 and len(res.output.strip().splitlines()) == 1, res.output
    assert res.output.startswith(f"Error: {ckpt}: tensor {name!r} has non-finite values"), res.output
    assert not out.exists()
    with torch.no_grad():
        weight.view(-1)[7] = 0.0
    save_checkpoint(ckpt, model, {"max_side": 100000, "scales": [1.0]})  # a test recipe the runtime refuses
    res = CliRunner().invoke(export_cli, [str(ckpt), "-o", str(out)])
    assert res.exit_code == 2 and "max_side must be a whole number of pixels in 16..8192" in res.output
    assert f"(the test recipe of {ckpt})" in res.output and not out.exists()
    res = CliRunner().invoke(export_cli, [str(ckpt), "-o", str(out), "--max-side", "64", "--scales", "1,nan"])
    assert res.exit_code == 2 and "scales must be finite positive numbers, got nan" in res.output
    nan = {"min_cosine": float("nan"), "max_abs": float("nan")}
    monkeypatch.setattr(onnx_export, "parity", lambda *a: dict(nan))
    res = CliRunner().invoke(export_cli, [str(ckpt), "-o", str(out), "--max-side", "64"])
    last = res.output.strip().splitlines()[-1]  # after the progress lines
    assert (
        res.exit_code == 2
        and last == "Error: day.onnx: onnxruntime disagrees with torch (cosine nan, max abs nan)"
    )
    assert not out.exists() and sorted(p.name for p in tmp_path.iterdir()) == ["model.pt"]


def _dark(img: np.ndarray) -> np.ndarray:
    return (img * 0.15).astype(np.uint8)


def test_calibration_sets_by_condition_subfolder_dataset_or_flat(tmp_path) -> None:
    """Each bin is calibrated on images of its own conditions: condition subfolders, a dataset's
    records, or (flat folder) all images; a bin with none of its own falls back to all."""
    from nightloc.export.quantize import calibration_sets

    sub = tmp_path / "sub"
    for i in range(5):
        write_rgb(sub / "night" / f"n{i}.png", _dark(_street_like(i)))
        write_rgb(sub / "sun" / f"s{i}.png", _street_like(10 + i))
        write_rgb(sub / "overcast-reference" / f"o{i}.png", _street_like(20 + i))
    sets, sources = calibration_sets(sub, BINS, 64, [1.0, 0.5])
    assert sources == {"day": "10 images of its conditions", "night": "5 images of its conditions"}
    assert len(sets["night"].calibrate) == 4 * 2 and len(sets["night"].held_out) == 1
    assert len(sets["day"].calibrate) == 8 * 2 and len(sets["day"].held_out) == 2
    bright = {b: float(np.mean([x.mean() for x in c.calibrate])) for b, c in sets.items()}
    assert bright["night"] < 0.3 * bright["day"]  # the night bin saw the night images only
    # a subfolder that names no condition or bin is an error naming it
    write_rgb(sub / "fog" / "f0.png", _street_like(30))
    with pytest.raises(NightlocError, match=r"sub/fog: not a condition or bin of the model"):
        calibration_sets(sub, BINS, 64, [1.0])
    # a dataset (poses.csv with conditions): bins by record condition; day has none -> all images
    ds = tmp_path / "ds"
    rows = ["name,condition,qw,qx,qy,qz,tx,ty,tz"]
    for i in range(4):
        write_rgb(ds / f"q{i}.png", _dark(_street_like(40 + i)))
        rows.append(f"q{i}.png,night-rain,1,0,0,0,{i},0,0")
    (ds / "poses.csv").write_text("\n".join(rows) + "\n")
    sets, sources = calibration_sets(ds, BINS, 64, [1.0])
    assert sources["night"] == "4 images of its conditions"
    assert sources["day"] == "all images (none of its conditions)"
    # a flat folder: one set, every bin
    flat = _calibration_folder(tmp_path / "flat", range(6))
    sets, sources = calibration_sets(flat, BINS, 64, [1.0])
    assert sets["day"] is sets["night"] and sources["night"] == "all images (a flat folder)"


def test_int8_export_calibrates_each_bin_on_its_conditions(tmp_path) -> None:
    """N_S=0 with per-condition calibration: the night graph's int8 ranges come from night images,
    so the two bins' int8 graphs differ though their fp32 graphs are one network."""
    ckpt, _, _ = _checkpoint(tmp_path, n_specific=0, white=False, max_side=64)
    calib = tmp_path / "calib"
    for i in range(5):
        write_rgb(calib / "night" / f"n{i}.png", _dark(_street_like(i)))
        write_rgb(calib / "overcast-reference" / f"o{i}.png", _street_like(20 + i))
    out = tmp_path / "model"
    res = CliRunner().invoke(export_cli, [str(ckpt), "-o", str(out), "--int8", "--calibration", str(calib)])
    assert res.exit_code == 0, res.output
    m = load_manifest(out)
    per_bin = m.extra["int8"]["calibration_per_bin"]
    assert per_bin["night"]["images"] == per_bin["day"]["images"] == "5 images of its conditions"
    assert m.branches["night"].data == m.branches["day"].data == ["_shared.onnx.data"]
    assert m.branches["night"].int8_sha256 != m.branches["day"].int8_sha256
    for b in BINS.names:
        assert m.branches[b].int8_cosine > 0.9
