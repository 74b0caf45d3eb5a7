"""README.md and docs/: the README is a short user's guide, and every table in docs/ is what
``benchmarks/report.py`` renders from the stored results (no hand-copied numbers)."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchmarks.report import DOC_BLOCK, doc_block, fill_docs  # noqa: E402

RESULTS = ROOT / "benchmarks" / "results"
DOCS = sorted((ROOT / "docs").glob("*.md"))
README = ROOT / "README.md"
DEMO = "python3 -m venv .venv && .venv/bin/pip install -q -e '.[train]' && .venv/bin/nightloc-demo runs/demo"
TESTS = "python3 -m venv .venv && .venv/bin/pip install -q -e '.[train,dev]' && .venv/bin/python -m pytest -q"


@pytest.mark.parametrize("page", DOCS, ids=[p.name for p in DOCS])
def test_docs_tables_equal_the_stored_results(page: Path) -> None:
    text = page.read_text(encoding="utf-8")
    assert fill_docs(text, RESULTS, str(page)) == text, (
        f"{page.name}: a generated table differs from benchmarks/results; "
        "run .venv/bin/python benchmarks/report.py --docs docs/"
    )


def test_the_study_pages_carry_generated_tables() -> None:
    blocks = {p.name: {m.group(2) for m in DOC_BLOCK.finditer(p.read_text(encoding="utf-8"))} for p in DOCS}
    assert {"gardens_point"} <= blocks["gardens-point.md"]
    assert {"gardens_point_train512", "gardens_point_whitening_pairs"} <= blocks["findings.md"]
    assert {"int8_recovery", "int8_float_layers", "int8_recovery_first6_ns2s0"} <= blocks["int8.md"]
    assert {"footprint", "footprint_peak"} <= blocks["footprint.md"]
    assert {"condition_auto"} <= blocks["condition-auto.md"]
    assert {"index_scale", "index_scale_faiss", "index_throughput"} <= blocks["index-scaling.md"]
    assert {"latency", "constant_cost"} <= blocks["latency.md"]
    assert {"nordland_finetune", "accuracy"} <= blocks["nordland-sped.md"]
    # every stored int8 recipe run is shown somewhere
    shown = set().union(*blocks.values())
    assert {p.stem for p in RESULTS.glob("int8_recovery*.json")} <= shown


def test_a_block_holds_the_stored_numbers_with_their_command() -> None:
    text = doc_block("footprint_peak", RESULTS)
    assert "benchmarks/footprint.py --peak-only" in text and "Intel" in text
    assert "| efficientnet_lite0 | 513.8 | 334.5 | 363.8 |" in text


def test_an_unknown_or_missing_block_is_an_error_naming_the_page(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match=r"^p\.md: no renderer for generated block 'nope'"):
        fill_docs("<!-- generated: nope -->\n<!-- /generated -->\n", RESULTS, "p.md")
    with pytest.raises(ValueError, match=r"^p\.md: .*latency\.json: no such results file"):
        fill_docs("<!-- generated: latency -->\n<!-- /generated -->\n", tmp_path, "p.md")


def test_report_docs_refills_stale_blocks_and_writes_nothing_on_error(tmp_path: Path) -> None:
    stale = "# t\n\n<!-- generated: constant_cost -->\nold numbers\n<!-- /generated -->\n"
    (tmp_path / "a.md").write_text(stale)
    cmd = [
        sys.executable,
        str(ROOT / "benchmarks" / "report.py"),
        "--results",
        str(RESULTS),
        "--docs",
        str(tmp_path),
    ]
    proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    new = (tmp_path / "a.md").read_text()
    assert "old numbers" not in new and "ratio_nc6_nc1" in new and new.endswith("<!-- /generated -->\n")
    (tmp_path / "a.md").write_text(stale)
    (tmp_path / "b.md").write_text("<!-- generated: nope -->\n<!-- /generated -->\n")
    proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert proc.returncode != 0 and "b.md: no renderer for generated block 'nope'" in proc.stderr
    assert (tmp_path / "a.md").read_text() == stale  # every page is checked before any is written


def test_readme_is_a_short_users_guide() -> None:
    text = README.read_text(encoding="utf-8")
    assert len(text.splitlines()) < 400
    assert not re.search(r"\bissues?\s*#?\d+", text, re.I), "product docs name no issue numbers"
    hashes = [
        w for w in re.findall(r"\b[0-9a-f]{7,40}\b", text) if re.search(r"[a-f]", w) and re.search(r"\d", w)
    ]
    assert not hashes, f"README names commit hashes: {hashes}"
    assert not re.search(r"\b20\d\d-\d\d-\d\d\b", text), "no dated log entries"
    assert "steal" not in text.lower()


def test_readme_starts_with_the_two_commands_ci_runs() -> None:
    text = README.read_text(encoding="utf-8")
    blocks = re.findall(r"```bash\n(.*?)\n```", text, re.S)
    assert blocks[:2] == [DEMO, TESTS]
    assert text.index(DEMO) < text.index("## ")  # before any section
    ci = [line.strip() for line in (ROOT / ".ci" / "run").read_text().strip().splitlines()]
    assert TESTS in ci  # CI runs exactly the README's test command ...
    others = [line for line in ci if "pytest" in line and line != TESTS]
    # ... and then only the training tests again under torch's other CPU kernels
    assert others == [
        "ATEN_CPU_CAPABILITY=$cap .venv/bin/python -m pytest -q -p no:cacheprovider tests/test_fit.py"
    ]


def test_links_in_readme_and_docs_resolve() -> None:
    for page in [README, *DOCS]:
        for target in re.findall(r"\]\(([^)#\s]+)(?:#[^)]*)?\)", page.read_text(encoding="utf-8")):
            if "://" in target:
                continue
            assert (page.parent / target).exists(), f"{page.relative_to(ROOT)}: broken link {target}"
