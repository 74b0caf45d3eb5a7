"""nightloc-index --backend faiss: factories, refinement, determinism, integrity, ids never -1."""

from __future__ import annotations

import json
import shutil
import sys
import threading

import numpy as np
import pytest
from click.testing import CliRunner

pytest.importorskip("faiss")

from nightloc.runtime.cli.index import cli  # noqa: E402
from nightloc.runtime.cli.run import cli as run_cli  # noqa: E402
from nightloc.runtime.core.errors import FormatError, NightlocError  # noqa: E402
from nightloc.runtime.describe.describer import Describer  # noqa: E402
from nightloc.runtime.index import build as index_mod  # noqa: E402
from nightloc.runtime.index import build_index, load_index  # noqa: E402
from nightloc.runtime.index import faiss_ivf as F  # noqa: E402
from nightloc.runtime.index import faiss_plan as P  # noqa: E402
from nightloc.runtime.index.shards import work_dir_of  # noqa: E402
from tiny_model import make_db_folder, make_images, make_tiny_model, noisy, write_rgb  # noqa: E402

N = 96  # enough for IVF2 (39 training vectors per list)
DIM = 48


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    root = tmp_path_factory.mktemp("wf")
    images = make_images(N, seed=31)
    model = make_tiny_model(root / "model")
    db = make_db_folder(root / "data", images)
    build_index(model, db, root / "flat", threads=1, backend="faiss")
    build_index(model, db, root / "ivf", threads=1, backend="faiss", backend_options={"factory": "IVF2,Flat"})
    build_index(model, db, root / "hnsw", threads=1)
    d = Describer(model, threads=1)
    queries = np.stack([d.describe(noisy(img, seed=500 + i), "night") for i, img in enumerate(images)])
    return {"root": root, "images": images, "model": model, "db": db, "queries": queries, "describer": d}


def _unit(rng: np.random.Generator, n: int, d: int = DIM) -> np.ndarray:
    x = rng.standard_normal((n, d), dtype=np.float32)
    return x / np.linalg.norm(x, axis=1, keepdims=True)


@pytest.fixture(scope="module")
def vecs():
    """3,000 clustered unit vectors (in chunks, as build_index hands them) and noisy queries of 60."""
    rng = np.random.default_rng(3)
    centres = _unit(rng, 40)
    x = centres[rng.integers(0, 40, 3000)] + 0.35 * _unit(rng, 3000)
    x = (x / np.linalg.norm(x, axis=1, keepdims=True)).astype(np.float32)
    q = x[:60] + 0.15 * _unit(rng, 60)
    q = np.ascontiguousarray((q / np.linalg.norm(q, axis=1, keepdims=True)).astype(np.float32))
    return {"x": x, "chunks": [x[i : i + 250] for i in range(0, 3000, 250)], "q": q}


def _build(tmp, vecs, threads=1, **options):
    tmp.mkdir(parents=True, exist_ok=True)
    lines: list[str] = []
    meta = F.build(tmp, vecs["chunks"], len(vecs["x"]), DIM, threads=threads, say=lines.append, **options)
    meta.update(descriptor_dim=DIM, count=len(vecs["x"]))
    return meta, lines


def _exact(x: np.ndarray, q: np.ndarray, k: int) -> np.ndarray:
    return np.argsort(-(q @ x.T), axis=1, kind="stable")[:, :k]


# -- through nightloc-index ----------------------------------------------------------------
@pytest.mark.parametrize("name", ["flat", "ivf"])
def test_retrieves_right_image_and_agrees_with_hnsw_and_exact(world, name):
    d = world["describer"]
    ix = load_index(world["root"] / name, d.manifest, d.manifest_hash)
    hn = load_index(world["root"] / "hnsw", d.manifest, d.manifest_hash)
    assert ix.backend == "faiss" and len(ix) == N
    ids, scores = ix.search(world["queries"], k=5)
    assert ids.dtype == np.int64 and scores.dtype == np.float32 and ids.shape == (N, 5)
    assert [ix.records[i].name for i in ids[:, 0]] == [f"db/{i:03d}.png" for i in range(N)]
    assert (np.diff(scores, axis=1) <= 1e-6).all()
    assert np.array_equal(ids[:, 0], hn.search(world["queries"], k=1)[0][:, 0])
    db = ix.vectors()  # Flat codes: the stored descriptors themselves
    np.testing.assert_array_equal(ids[:, :5], _exact(db, world["queries"], 5))
    np.testing.assert_allclose(scores, np.take_along_axis(world["queries"] @ db.T, ids, 1), atol=1e-5)
    np.testing.assert_allclose(db, hn.vectors(), atol=1e-6)


def test_metadata_files_and_nprobe_override(world):
    meta = json.loads((world["root"] / "ivf" / "index.json").read_text())
    assert meta["backend"] == "faiss" and meta["metric"] == "ip" and meta["factory"] == "IVF2,Flat"
    assert (meta["nlist"], meta["nprobe"], meta["ntotal"], meta["refine"]) == (2, 2, N, False)
    assert meta["train_size"] == min(N, P.TRAIN_PER_LIST * 2) and meta["is_trained"] and meta["faiss_version"]
    header = {"fourcc": "IwFl", "d": DIM, "ntotal": N, "is_trained": True, "metric_type": 0}
    assert meta["faiss_header"] == header
    files = ["faiss.index", "index.json", "records.jsonl"]
    assert sorted(p.name for p in (world["root"] / "ivf").iterdir()) == files
    assert meta["faiss_size"] == (world["root"] / "ivf" / "faiss.index").stat().st_size
    flat = json.loads((world["root"] / "flat" / "index.json").read_text())
    assert (flat["factory"], flat["factory_given"], flat["nprobe"], flat["nlist"]) == (
        "Flat",
        None,
        None,
        None,
    )
    ix = load_index(world["root"] / "ivf", world["model"], nprobe=1)
    assert ix.ann.search_param == "nprobe=1" and ix.ann.ivf.nprobe == 1
    assert load_index(world["root"] / "ivf", world["model"]).ann.search_param == "nprobe=2"
    assert load_index(world["root"] / "flat").ann.search_param == "exhaustive"
    with pytest.raises(NightlocError, match="a faiss index has no HNSW settings"):
        _ = ix.ef


def test_ids_never_minus_one_when_nprobe_finds_too_few(world):
    ix = load_index(world["root"] / "ivf", world["model"], nprobe=1)
    sizes = [ix.ann.ivf.invlists.list_size(i) for i in range(2)]
    assert min(sizes) < N  # one list holds fewer than k=N: faiss alone pads with -1
    raw_d, raw_i = ix.ann.faiss.search(world["queries"][:4], N)
    assert (raw_i == -1).any()
    ids, scores = ix.search(world["queries"][:4], k=N)
    assert ids.shape == (4, N) and (ids >= 0).all() and np.isfinite(scores).all()
    assert all(sorted(row) == list(range(N)) for row in ids.tolist())
    assert ix.ann.ivf.nprobe == 1  # widened for the short rows only, then restored
    one, _ = ix.search(world["queries"][0], k=N // 2 + 10)  # more than the smaller list
    assert one.shape == (1, N // 2 + 10) and (one >= 0).all()


def test_cli_index_then_run_unchanged(world, tmp_path):
    out = tmp_path / "i"
    args = ["--model", str(world["model"]), "--db", str(world["db"]), "-o", str(out), "--threads", "1", "-q"]
    r = CliRunner().invoke(cli, [*args, "--backend", "faiss", "--factory", "IVF2,Flat", "--nprobe", "1"])
    assert r.exit_code == 0, r.output
    assert f"indexed {N} images (0 skipped" in r.output
    meta = json.loads((out / "index.json").read_text())
    assert (meta["backend"], meta["factory"], meta["nprobe"]) == ("faiss", "IVF2,Flat", 1)
    q = tmp_path / "q" / "night" / "rear"
    for i in range(5):
        write_rgb(q / f"{i:03d}.png", noisy(world["images"][i], seed=i))
    res = tmp_path / "res.txt"
    r = CliRunner().invoke(
        run_cli,
        ["--model", str(world["model"]), "--index", str(out), "--threads", "1", "-q", str(tmp_path / "q"),
         "--condition-from-path", "-o", str(res), "--topk", "60", "--fuse-topk", "3"],
    )  # fmt: skip
    assert r.exit_code == 0, r.output
    assert "localized 5/5 images (0 failed" in r.output
    rows = [json.loads(x) for x in (tmp_path / "res.jsonl").read_text().splitlines()]
    assert [x["topk_names"][0] for x in rows] == [f"db/{i:03d}.png" for i in range(5)]
    assert all(len(x["topk_names"]) == 60 for x in rows)  # nprobe=1 finds fewer: widened, never -1
    r = CliRunner().invoke(
        run_cli,
        ["--model", str(world["model"]), "--index", str(out), "--threads", "1", "-q", str(tmp_path / "q"),
         "--condition-from-path", "-o", str(tmp_path / "r2.txt"), "--nprobe", "2"],
    )  # fmt: skip
    assert r.exit_code == 0, r.output


@pytest.mark.parametrize(
    "index, flag, named",
    [
        (
            "hnsw",
            ["--nprobe", "4"],
            "--nprobe is an option of --backend faiss: {ix} is an index of --backend hnsw",
        ),
        ("ivf", ["--ef", "40"], "--ef is an option of --backend hnsw: {ix} is an index of --backend faiss"),
    ],
)
def test_run_refuses_the_other_backends_search_option_before_any_work(
    world, tmp_path, monkeypatch, index, flag, named
):
    from nightloc.runtime.cli import run as run_mod

    def no_work(*a, **k):
        raise AssertionError("the model or index was loaded before the options were checked")

    monkeypatch.setattr(run_mod, "Localizer", no_work)
    write_rgb(tmp_path / "q" / "0.png", world["images"][0])
    ix, out = world["root"] / index, tmp_path / "r.txt"
    r = CliRunner().invoke(
        run_cli,
        ["--model", str(world["model"]), "--index", str(ix), "-q", str(tmp_path / "q"),
         "--condition", "night", "-o", str(out), *flag],
    )  # fmt: skip
    assert r.exit_code == 2, r.output
    assert r.output.startswith("Error: " + named.format(ix=ix)) and r.output.count("\n") == 1, r.output
    assert not out.exists() and not out.with_suffix(".jsonl").exists()
    with pytest.raises(NightlocError, match="is an option of --backend"):  # the API the same
        load_index(ix, ef=40) if index == "ivf" else load_index(ix, nprobe=4)


def test_too_many_lists_is_an_error_before_any_work(world, tmp_path, monkeypatch):
    def refuse(*a, **k):
        raise AssertionError("an image was described")

    monkeypatch.setattr(Describer, "describe_bin", refuse)
    with pytest.raises(NightlocError, match=r"IVF4 needs >= 156 descriptors .* has 96: use IVF2 or fewer"):
        build_index(
            world["model"],
            world["db"],
            tmp_path / "i",
            backend="faiss",
            backend_options={"factory": "IVF4,Flat"},
        )
    assert not work_dir_of(tmp_path / "i").exists() and not (tmp_path / "i").exists()
    r = CliRunner().invoke(
        cli,
        ["--model", str(world["model"]), "--db", str(world["db"]), "-o", str(tmp_path / "j"), "-q",
         "--backend", "faiss", "--factory", "IVF9,Nope"],
    )  # fmt: skip
    assert r.exit_code != 0 and "faiss factory 'IVF9,Nope':" in r.output
    assert len(r.output.strip().splitlines()) == 1, r.output


def test_build_is_byte_identical(world, tmp_path):
    opts = {"factory": "IVF2,Flat"}
    build_index(world["model"], world["db"], tmp_path / "a", threads=1, backend="faiss", backend_options=opts)
    a = (tmp_path / "a" / "faiss.index").read_bytes()
    assert a == (world["root"] / "ivf" / "faiss.index").read_bytes()
    meta = json.loads((tmp_path / "a" / "index.json").read_text())
    first = json.loads((world["root"] / "ivf" / "index.json").read_text())
    assert meta["faiss_sha256"] == first["faiss_sha256"] and meta["faiss_size"] == first["faiss_size"]


# -- integrity ------------------------------------------------------------------------------
@pytest.fixture()
def no_read(monkeypatch):
    """faiss must not be asked to read a file the checks refuse."""

    def refuse(*a, **k):
        raise AssertionError("faiss.read_index called")

    monkeypatch.setattr(F.faiss, "read_index", refuse)


def test_truncated_garbage_and_corrupt_files_are_refused_before_faiss_reads(world, tmp_path, no_read):
    bad = tmp_path / "bad"
    shutil.copytree(world["root"] / "ivf", bad)
    f = bad / "faiss.index"
    data = f.read_bytes()
    meta = json.loads((bad / "index.json").read_text())
    f.write_bytes(data[: len(data) // 2])
    with pytest.raises(
        FormatError, match=r"faiss.index: corrupt or truncated faiss index: \d+ bytes, index.json"
    ):
        load_index(bad)
    f.write_bytes(data[:10])
    (bad / "index.json").write_text(json.dumps({**meta, "faiss_size": 10}))
    with pytest.raises(FormatError, match=r"truncated faiss index \(10 bytes, header needs 37\)"):
        load_index(bad, verify=False)
    (bad / "index.json").write_text(json.dumps(meta))
    f.write_bytes(bytes(len(data)))  # right size, garbage header
    with pytest.raises(FormatError, match="header does not match index.json"):
        load_index(bad)
    flipped = bytearray(data)
    flipped[-7] ^= 0xFF  # header fine, body corrupt
    f.write_bytes(bytes(flipped))
    with pytest.raises(FormatError, match="faiss.index: corrupt faiss index: sha256 does not match"):
        load_index(bad)
    f.write_bytes(data)
    (bad / "index.json").write_text(json.dumps({**meta, "descriptor_dim": 32}))
    with pytest.raises(FormatError, match="header does not match"):
        load_index(bad)
    f.unlink()
    (bad / "index.json").write_text(json.dumps(meta))
    with pytest.raises(FormatError, match="faiss index file missing"):
        load_index(bad)
    (bad / "index.json").write_text(json.dumps({k: v for k, v in meta.items() if k != "faiss_sha256"}))
    with pytest.raises(FormatError, match=r"missing keys \['faiss_sha256'\]"):
        load_index(bad)


def test_raw_vectors_file_is_checked(vecs, tmp_path, no_read):
    meta, _ = _build(tmp_path, vecs, factory="IVF8,PQ8x4np")
    assert meta["refine"] and meta["raw_size"] == 3000 * DIM * 4
    raw = tmp_path / "vectors.f32"
    data = raw.read_bytes()
    raw.write_bytes(data[:-4])
    with pytest.raises(FormatError, match="vectors.f32: corrupt or truncated raw vectors"):
        F.load(tmp_path, meta, verify=False, threads=1)
    raw.write_bytes(data[:-4] + b"\0\0\0\0")
    with pytest.raises(FormatError, match="vectors.f32: corrupt raw vectors: sha256"):
        F.load(tmp_path, meta, verify=True, threads=1)
    raw.unlink()
    with pytest.raises(FormatError, match="raw vectors file missing"):
        F.load(tmp_path, meta, verify=False, threads=1)


# -- the module on plain arrays: PQ, refinement, determinism ----------------------------------
def test_refinement_restores_exact_ranking_and_vectors(vecs, tmp_path):
    x, q = vecs["x"], vecs["q"]
    plain, _ = _build(tmp_path / "p", vecs, factory="IVF8,PQ8x4np", refine=False)
    refined, _ = _build(tmp_path / "r", vecs, factory="IVF8,PQ8x4np")  # PQ: refined by default
    assert not plain["refine"] and refined["refine"] and refined["refine_factor"] == F.REFINE_FACTOR
    assert plain["code_bytes"] == 4 and refined["faiss_sha256"] == plain["faiss_sha256"]
    sp = F.load(tmp_path / "p", plain, verify=True, threads=1)
    sr = F.load(tmp_path / "r", refined, verify=True, threads=1)
    assert sr.search_param == f"nprobe=8,refine={F.REFINE_FACTOR}x"
    truth = _exact(x, q, 10)
    ip, _ = sp.search(q, 10)
    ir, dr = sr.search(q, 10)
    rec_plain, rec_refined = (ip[:, 0] == truth[:, 0]).mean(), (ir[:, 0] == truth[:, 0]).mean()
    assert rec_refined >= 0.95 and rec_plain < 0.5  # 4-byte codes alone mostly miss the top-1
    np.testing.assert_allclose(dr, np.take_along_axis(q @ x.T, ir, 1), atol=1e-5)  # exact scores
    np.testing.assert_array_equal(sr.vectors([7, 2999]), x[[7, 2999]])
    approx = sp.vectors([7, 2999])  # reconstructed from the PQ codes: close, not equal
    assert approx.shape == (2, DIM) and 0 < np.abs(approx - x[[7, 2999]]).max() < 0.5


def test_fill_is_deterministic_across_threads_and_runs(vecs, tmp_path, monkeypatch):
    monkeypatch.setattr(F, "FILL_BATCH", 300)  # 10 shards filled in parallel, merged in order
    m1, _ = _build(tmp_path / "a", vecs, threads=1, factory="IVF8,PQ8x4np", seed=5)
    m2, _ = _build(tmp_path / "b", vecs, threads=2, factory="IVF8,PQ8x4np", seed=5)
    m3, _ = _build(tmp_path / "c", vecs, threads=2, factory="IVF8,PQ8x4np", seed=5)
    a, b, c = ((tmp_path / s / "faiss.index").read_bytes() for s in "abc")
    assert a == b == c and m1["faiss_sha256"] == m2["faiss_sha256"]
    m4, _ = _build(tmp_path / "d", vecs, threads=2, factory="IVF8,PQ8x4np", seed=6)
    assert m4["faiss_sha256"] != m1["faiss_sha256"]  # the seed does reach the training


def test_shards_merged_like_one_sequential_add(vecs, tmp_path, monkeypatch):
    monkeypatch.setattr(F, "FILL_BATCH", 400)  # chunks of 250 regrouped: 6 shards of 500 rows
    real, where = F._fill_batch, []

    def spy(empty, x, start):
        where.append((threading.current_thread() is threading.main_thread(), start, len(x)))
        return real(empty, x, start)

    monkeypatch.setattr(F, "_fill_batch", spy)
    merged, _ = _build(tmp_path / "m", vecs, threads=2, factory="IVF8,Flat")
    assert sorted(s for _, s, _ in where) == list(range(0, 3000, 500)) and not any(m for m, _, _ in where)
    index = F.train_index(
        P.plan_factory(3000, DIM, "IVF8,Flat"), DIM, F.sample_rows(vecs["chunks"], 3000, 400, 0), threads=1
    )
    index.add(vecs["x"])
    F.faiss.write_index(index, str(tmp_path / "seq.index"))
    assert (tmp_path / "seq.index").read_bytes() == (tmp_path / "m" / "faiss.index").read_bytes()


def test_polysemous_pq_is_built_without_it_and_says_so(vecs, tmp_path):
    meta, lines = _build(tmp_path, vecs, factory="IVF8,PQ8x4")
    assert meta["factory"] == "IVF8,PQ8x4np" and meta["factory_given"] == "IVF8,PQ8x4"
    assert any("polysemous" in s and "'IVF8,PQ8x4np'" in s for s in lines)
    assert P.plan_factory(3000, DIM, "OPQ8_48,IVF8,PQ8x4").factory == "OPQ8_48,IVF8,PQ8x4np"


def test_pq_training_needs_enough_descriptors():
    with pytest.raises(NightlocError, match=r"PQ of 256 centroids needs >= 9,984 descriptors .*\(PQ8x4np\)"):
        P.plan_factory(3000, DIM, "IVF8,PQ8np")
    with pytest.raises(NightlocError, match=r"IVF8 needs >= 312 .* has 100: use IVF2"):
        P.plan_factory(100, DIM, "IVF8,Flat")
    with pytest.raises(NightlocError, match=r"has 20: use 'Flat'"):
        P.plan_factory(20, DIM, "IVF1,Flat")


def test_automatic_factory_and_nprobe_by_size():
    assert P.flat_max(512) == 50_000 and P.ivf_flat_max(512) == 1_000_000 and P.flat_max(2048) == 12_500
    assert P.auto_factory(50_000, 512) == "Flat"
    assert P.auto_factory(50_001, 512) == "IVF1024,Flat"
    assert P.auto_factory(1_000_000, 512) == "IVF4096,Flat"
    assert P.auto_factory(1_000_001, 512) == "IVF4096,PQ64np"
    assert P.auto_factory(10_000_000, 512) == "IVF4096,PQ64np"  # nlist stops at MAX_AUTO_NLIST
    assert P.auto_factory(20_000, 2048) == "IVF512,Flat"  # the exact scan is bounded by n x dim
    assert P.default_nlist(200_000) == 2048 and P.default_nlist(10**8) == P.MAX_AUTO_NLIST
    assert P.pq_m(512) == 64 and P.pq_m(2048) == 64 and P.pq_m(48) == 6 and P.pq_m(100) == 10
    for n in (39, 100, 5_000, 80_000, 3_000_000):
        assert P.default_nlist(n) <= n // 39 and P.default_nlist(n) & (P.default_nlist(n) - 1) == 0
    steps = P.NPROBE_BY_SIZE
    for j, (limit, nprobe) in enumerate(steps):
        assert P.default_nprobe(limit, 1 << 20) == nprobe
        nxt = steps[j + 1][1] if j + 1 < len(steps) else P.NPROBE_LARGE
        assert P.default_nprobe(limit + 1, 1 << 20) == nxt
    assert P.default_nprobe(10**9, 8) == 8  # never more lists than there are


def test_missing_faiss_is_one_line_before_any_work(world, tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "faiss", None)  # import faiss -> ImportError
    monkeypatch.delitem(sys.modules, "nightloc.runtime.index.faiss_ivf")

    def refuse(*a, **k):
        raise AssertionError("work started")

    monkeypatch.setattr(index_mod, "Describer", refuse)
    with pytest.raises(
        NightlocError, match=r"^backend faiss needs faiss-cpu: pip install 'nightloc\[faiss\]'"
    ):
        build_index(world["model"], world["db"], tmp_path / "i", backend="faiss")
