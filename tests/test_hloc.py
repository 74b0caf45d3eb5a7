"""hloc interop: global-descriptor files and retrieval pairs, read back as hloc's readers do."""

from __future__ import annotations

import collections.abc
import glob
import json
from collections import defaultdict
from pathlib import Path

import h5py
import numpy as np
import pytest
from click.testing import CliRunner

from conftest import data_dir
from nightloc.runtime.cli.index import cli as index_cli
from nightloc.runtime.cli.run import cli as run_cli
from nightloc.runtime.formats.hloc import (
    read_global_descriptors,
    read_pairs,
    write_global_descriptors,
    write_pairs,
)
from nightloc.runtime.index import load_index
from nightloc.runtime.readers import open_dataset
from nightloc.synth import synthesize
from tiny_model import make_tiny_model

torch = pytest.importorskip("torch", reason="hloc's pairs_from_retrieval runs on torch (the [train] extra)")


# -- hloc's own code ------------------------------------------------------------------------
# hloc (github.com/cvg/Hierarchical-Localization) is not on PyPI, so the functions below are
# copied from it, verbatim but for the marked lines, from commit c13273bd0ecc2917a35910fd843712a1c6243193:
# hloc/utils/io.py (list_h5_names), hloc/utils/parsers.py (parse_image_list without intrinsics,
# parse_retrieval), hloc/pairs_from_retrieval.py (parse_names, get_descriptors,
# pairs_from_score_matrix, main without db_model and logging), hloc/pipelines/RobotCar/pipeline.py
# (generate_query_list). hloc: Copyright ETH Zurich CVG, Apache License 2.0.


def list_h5_names(path):
    names = []
    with h5py.File(str(path), "r", libver="latest") as fd:

        def visit_fn(_, obj):
            if isinstance(obj, h5py.Dataset):
                names.append(obj.parent.name.strip("/"))

        fd.visititems(visit_fn)
    return list(set(names))


def parse_image_list(path):  # hloc: with_intrinsics=False (no pycolmap)
    images = []
    with open(path) as f:
        for line in f:
            line = line.strip("\n")
            if len(line) == 0 or line[0] == "#":
                continue
            name, *data = line.split()
            images.append(name)
    assert len(images) > 0
    return images


def parse_retrieval(path):
    retrieval = defaultdict(list)
    with open(path) as f:
        for p in f.read().rstrip("\n").split("\n"):
            if len(p) == 0:
                continue
            q, r = p.split()
            retrieval[q].append(r)
    return dict(retrieval)


def parse_names(prefix, names, names_all):
    if prefix is not None:
        if not isinstance(prefix, str):
            prefix = tuple(prefix)
        names = [n for n in names_all if n.startswith(prefix)]
        if len(names) == 0:
            raise ValueError(f"Could not find any image with the prefix `{prefix}`.")
    elif names is not None:
        if isinstance(names, (str, Path)):
            names = parse_image_list(names)  # hloc: parse_image_lists (a glob of list files)
        elif isinstance(names, collections.abc.Iterable):
            names = list(names)
        else:
            raise ValueError(f"Unknown type of image list: {names}.")
    else:
        names = names_all
    return names


def get_descriptors(names, path, name2idx=None, key="global_descriptor"):
    if name2idx is None:
        with h5py.File(str(path), "r", libver="latest") as fd:
            desc = [fd[n][key].__array__() for n in names]
    else:
        desc = []
        for n in names:
            with h5py.File(str(path[name2idx[n]]), "r", libver="latest") as fd:
                desc.append(fd[n][key].__array__())
    return torch.from_numpy(np.stack(desc, 0)).float()


def pairs_from_score_matrix(scores, invalid, num_select, min_score=None):
    assert scores.shape == invalid.shape
    if isinstance(scores, np.ndarray):
        scores = torch.from_numpy(scores)
    invalid = torch.from_numpy(invalid).to(scores.device)
    if min_score is not None:
        invalid |= scores < min_score
    scores.masked_fill_(invalid, float("-inf"))

    topk = torch.topk(scores, num_select, dim=1)
    indices = topk.indices.cpu().numpy()
    valid = topk.values.isfinite().cpu().numpy()

    pairs = []
    for i, j in zip(*np.where(valid), strict=True):  # hloc: no strict= (ruff B905)
        pairs.append((i, indices[i, j]))
    return pairs


def pairs_from_retrieval(
    descriptors, output, num_matched, query_prefix=None, query_list=None, db_prefix=None, db_list=None,
    db_descriptors=None,
):  # fmt: skip
    if db_descriptors is None:
        db_descriptors = descriptors
    if isinstance(db_descriptors, (Path, str)):
        db_descriptors = [db_descriptors]
    name2db = {n: i for i, p in enumerate(db_descriptors) for n in list_h5_names(p)}
    db_names_h5 = list(name2db.keys())
    query_names_h5 = list_h5_names(descriptors)

    db_names = parse_names(db_prefix, db_list, db_names_h5)
    if len(db_names) == 0:
        raise ValueError("Could not find any database image.")
    query_names = parse_names(query_prefix, query_list, query_names_h5)

    device = "cuda" if torch.cuda.is_available() else "cpu"
    db_desc = get_descriptors(db_names, db_descriptors, name2db)
    query_desc = get_descriptors(query_names, descriptors)
    sim = torch.einsum("id,jd->ij", query_desc.to(device), db_desc.to(device))

    # Avoid self-matching
    self = np.array(query_names)[:, None] == np.array(db_names)[None]
    pairs = pairs_from_score_matrix(sim, self, num_matched, min_score=0)
    pairs = [(query_names[i], db_names[j]) for i, j in pairs]

    with open(output, "w") as f:
        f.write("\n".join(" ".join([i, j]) for i, j in pairs))


def generate_query_list(dataset, image_dir, path):
    h, w = 1024, 1024
    intrinsics_filename = "intrinsics/{}_intrinsics.txt"
    cameras = {}
    for side in ["left", "right", "rear"]:
        with open(dataset / intrinsics_filename.format(side)) as f:
            fx = f.readline().split()[1]
            fy = f.readline().split()[1]
            cx = f.readline().split()[1]
            cy = f.readline().split()[1]
            assert fx == fy
            params = ["SIMPLE_RADIAL", w, h, fx, cx, cy, 0.0]
            cameras[side] = [str(p) for p in params]

    queries = glob.glob((image_dir / "**/*.jpg").as_posix(), recursive=True)
    queries = [Path(q).relative_to(image_dir.parents[0]).as_posix() for q in sorted(queries)]

    out = [[q] + cameras[Path(q).parent.name] for q in queries]
    with open(path, "w") as f:
        f.write("\n".join(map(" ".join, out)))


# -- tests ---------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def world_run(tmp_path_factory):
    root = tmp_path_factory.mktemp("hloc")
    world = synthesize(root / "world", seed=3, quick=True)
    model = make_tiny_model(root / "model")
    r = CliRunner().invoke(
        index_cli,
        [
            "--model",
            str(model),
            "--db",
            str(world),
            "-o",
            str(root / "idx"),
            "--h5",
            str(root / "db.h5"),
            "-q",
        ],
    )
    assert r.exit_code == 0, r.output
    night = world / "images" / "night"  # every camera, as hloc's RobotCar query lists hold them
    args = ["--model", str(model), "--index", str(root / "idx"), "--threads", "1", "-q"]
    out = [
        "-o",
        str(root / "r.txt"),
        "--pairs",
        str(root / "pairs.txt"),
        "--top-k",
        "5",
        "--h5",
        str(root / "q.h5"),
    ]
    r = CliRunner().invoke(run_cli, [str(night), "--condition", "night", *args, *out])
    assert r.exit_code == 0, r.output
    return {"root": root, "world": world, "output": r.output, "night": night}


def test_database_file_holds_every_indexed_image(world_run):
    root, world = world_run["root"], world_run["world"]
    db = open_dataset(world).database
    names = list_h5_names(root / "db.h5")
    assert sorted(names) == sorted(r.name for r in db)  # overcast-reference/<cam>/<ts>.jpg
    ix = load_index(root / "idx")
    desc = get_descriptors([r.name for r in ix.records], root / "db.h5").numpy()
    assert desc.shape == (len(db), ix.dim)
    np.testing.assert_allclose(np.linalg.norm(desc, axis=1), 1.0, atol=1e-5)  # final descriptors
    # the stored descriptor retrieves itself first through the index
    ids, _ = ix.search(desc[:5], k=1)
    assert ids[:, 0].tolist() == list(range(5))


def test_query_file_and_pairs_agree_with_the_jsonl(world_run):
    root = world_run["root"]
    rows = [json.loads(x) for x in (root / "r.jsonl").read_text().splitlines()]
    assert rows and all(r["name"].startswith("night/") for r in rows)
    q = read_global_descriptors(root / "q.h5")
    assert sorted(q) == sorted(r["name"] for r in rows) == sorted(list_h5_names(root / "q.h5"))
    pairs = read_pairs(root / "pairs.txt")
    assert pairs == [(r["name"], d) for r in rows for d in r["topk_names"][:5]]
    assert len(pairs) == 5 * len(rows)
    # the pairs are the nearest database descriptors of each query descriptor, best first
    db = read_global_descriptors(root / "db.h5")
    names = sorted(db)
    mat = np.stack([db[n] for n in names])
    for r in rows[:3]:
        best = [names[i] for i in np.argsort(-(mat @ q[r["name"]]))[:5]]
        assert [d for qn, d in pairs if qn == r["name"]] == best
    assert "wrote the hloc retrieval pairs" in world_run["output"]


def test_writers_refuse_bad_names_and_write_nothing(tmp_path):
    d = np.ones(4, np.float32) / 2
    with pytest.raises(ValueError, match="repeated"):
        write_global_descriptors(tmp_path / "a.h5", [("x/1.jpg", d), ("x/1.jpg", d)])
    with pytest.raises(ValueError, match="non-finite"):
        write_global_descriptors(tmp_path / "a.h5", [("x/1.jpg", d * np.nan)])
    with pytest.raises(ValueError, match="whitespace"):
        write_pairs(tmp_path / "p.txt", [("a b.jpg", "db/1.jpg")])
    assert list(tmp_path.iterdir()) == []


def test_existing_outputs_need_overwrite(world_run):
    root = world_run["root"]
    before = (root / "q.h5").read_bytes()
    args = ["--model", str(root / "model"), "--index", str(root / "idx"), "--threads", "1", "-q"]
    r = CliRunner().invoke(
        run_cli,
        [
            str(world_run["night"]),
            "--condition",
            "night",
            *args,
            "-o",
            str(root / "r2.txt"),
            "--h5",
            str(root / "q.h5"),
        ],
    )
    assert r.exit_code == 2 and "--h5" in r.output and "--overwrite" in r.output
    assert (root / "q.h5").read_bytes() == before and not (root / "r2.txt").exists()


def test_hloc_pairs_from_retrieval_gives_nightlocs_pairs(world_run, tmp_path):
    """hloc's RobotCar query list of the world and hloc's pairs_from_retrieval on nightloc's
    two h5 files: the same query names and exactly nightloc's pairs, best first."""
    root, world = world_run["root"], world_run["world"]
    qlist = tmp_path / "night_queries_with_intrinsics.txt"
    generate_query_list(world, world / "images" / "night", qlist)
    rows = [json.loads(x) for x in (root / "r.jsonl").read_text().splitlines()]
    assert parse_image_list(qlist) == [r["name"] for r in rows]  # hloc's names are nightloc's, in order
    out = tmp_path / "pairs-query-nightloc5.txt"
    pairs_from_retrieval(root / "q.h5", out, 5, query_list=qlist, db_descriptors=root / "db.h5")
    assert out.read_text().splitlines() == (root / "pairs.txt").read_text().splitlines()
    assert parse_retrieval(out) == {r["name"]: r["topk_names"][:5] for r in rows}
    # hloc's db_prefix selection gives the same (the database is every name of db.h5)
    out2 = tmp_path / "p2.txt"
    db = root / "db.h5"
    pairs_from_retrieval(root / "q.h5", out2, 5, query_list=qlist, db_descriptors=db, db_prefix="o")
    assert out2.read_text() == out.read_text()


def test_hloc_aachen_query_list_names_are_nightlocs(tmp_path):
    """hloc's Aachen query list (queries/*_queries_with_intrinsics.txt) holds the names
    nightloc gives those images, from the Aachen layout and from its kapture twin (--images)."""
    from nightloc.runtime.readers import query_name

    sample = data_dir("aachen-day-night-sample")
    names = parse_image_list(sample / "queries" / "day_time_queries_with_intrinsics.txt")
    imgs = sample / "images_upright"
    assert [query_name(imgs / n, sample, "aachen")[0] for n in names] == names
    pytest.importorskip("kapture")
    kap = [query_name(imgs / n, sample / "kapture", "kapture", images=imgs)[0] for n in names]
    assert kap == names
