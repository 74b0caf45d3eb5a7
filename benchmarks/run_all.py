"""Run all five benchmarks one after the other, write their JSON, then ``RESULTS.md``.

The study pages of ``docs/`` show tables of the same JSON: after a run into
``benchmarks/results``, refill them with ``python benchmarks/report.py --docs docs/``
(``tests/test_docs.py`` fails while they differ).

    python benchmarks/run_all.py --quick --out benchmarks/results/      # smoke run, < 5 min
    python benchmarks/run_all.py --out benchmarks/results/              # the real tables

Each benchmark runs in its own process (pinned to ``--cores``), so one's memory or thread
pools never leak into the next; a failing benchmark is recorded and the others still run.
Extra model options (trained checkpoints for the accuracy table) pass through
``--accuracy-args``.
"""

from __future__ import annotations

import shlex
import subprocess
import sys
import time
from pathlib import Path

if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import click  # noqa: E402

from benchmarks.common import (  # noqa: E402
    ROOT,
    command_line,
    cpu_times,
    machine_info,
    machine_line,
    portable,
    steal_fraction,
)

HERE = Path(__file__).resolve().parent


def plan(out: Path, quick: bool, cores: int, extra: dict[str, str]) -> list[tuple[str, list[str]]]:
    """(name, argv) of every benchmark, in run order."""
    q = ["--quick"] if quick else []
    c = ["--cores", str(cores)]
    py = sys.executable

    def script(name: str) -> str:
        return str((HERE / f"{name}.py").relative_to(ROOT))

    return [
        (
            "index_scale",
            [
                py,
                script("index_scale"),
                *q,
                *c,
                "--json",
                str(out / "index_scale.json"),
                *shlex.split(extra.get("index_scale", "")),
            ],
        ),
        (
            "latency",
            [
                py,
                script("latency"),
                *q,
                *c,
                "--json",
                str(out / "latency.json"),
                *shlex.split(extra.get("latency", "")),
            ],
        ),
        (
            "constant_cost",
            [
                py,
                script("latency"),
                *q,
                *c,
                "--conditions",
                "1,3,6",
                "--json",
                str(out / "constant_cost.json"),
                *shlex.split(extra.get("constant_cost", "")),
            ],
        ),
        (
            "index_throughput",
            [
                py,
                script("index_throughput"),
                *q,
                *c,
                "--json",
                str(out / "index_throughput.json"),
                *shlex.split(extra.get("index_throughput", "")),
            ],
        ),
        (
            "accuracy",
            [
                py,
                script("accuracy"),
                *q,
                *c,
                "--json",
                str(out / "accuracy.json"),
                *shlex.split(extra.get("accuracy", "")),
            ],
        ),
    ]


@click.command(context_settings={"help_option_names": ["-h", "--help"]})
@click.option("--quick", is_flag=True, help="Every benchmark at small sizes (under 5 minutes in all).")
@click.option(
    "--out", "out_dir", default="benchmarks/results", show_default=True, type=click.Path(file_okay=False)
)
@click.option(
    "--report",
    "report_path",
    default="benchmarks/RESULTS.md",
    show_default=True,
    type=click.Path(dir_okay=False),
    help="Markdown report written from the JSON.",
)
@click.option(
    "--only",
    default=None,
    help="Comma-separated subset of: index_scale, latency, constant_cost, index_throughput, accuracy.",
)
@click.option("--cores", default=2, show_default=True)
@click.option(
    "--timeout", default=None, type=float, help="Seconds allowed per benchmark [quick 420, else none]."
)
@click.option("--index-scale-args", default="", help="Extra arguments for index_scale.py.")
@click.option("--latency-args", default="", help="Extra arguments for latency.py.")
@click.option("--constant-cost-args", default="", help="Extra arguments for latency.py --conditions.")
@click.option("--index-throughput-args", default="", help="Extra arguments for index_throughput.py.")
@click.option("--accuracy-args", default="", help="Extra arguments for accuracy.py (e.g. --trained ...).")
def main(
    quick,
    out_dir,
    report_path,
    only,
    cores,
    timeout,
    index_scale_args,
    latency_args,
    constant_cost_args,
    index_throughput_args,
    accuracy_args,
) -> None:
    """Run the benchmarks and write OUT/*.json and the report."""
    from benchmarks import report
    from nightloc.runtime.core import write_json_atomic, write_text_atomic

    started = time.time()
    out = Path(out_dir).resolve()
    out.mkdir(parents=True, exist_ok=True)
    print(machine_line(machine_info()), flush=True)
    extra = {
        "index_scale": index_scale_args,
        "latency": latency_args,
        "constant_cost": constant_cost_args,
        "index_throughput": index_throughput_args,
        "accuracy": accuracy_args,
    }
    steps = plan(out, quick, cores, extra)
    if only:
        want = {s.strip() for s in only.split(",")}
        unknown = want - {n for n, _ in steps}
        if unknown:
            raise click.BadParameter(
                f"unknown benchmark(s) {', '.join(sorted(unknown))}", param_hint="--only"
            )
        steps = [s for s in steps if s[0] in want]
    timeout = timeout if timeout is not None else (420.0 if quick else None)
    runs = []
    for name, argv in steps:
        print(f"\n=== {name}: {shlex.join(argv)}", flush=True)
        t0, cpu0 = time.time(), cpu_times()
        err = None
        try:
            proc = subprocess.run(
                argv, cwd=ROOT, timeout=timeout, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True
            )
            rc = proc.returncode
            tail = proc.stdout.strip().splitlines()
            print("\n".join(tail[-40:]), flush=True)
            if rc != 0:
                err = tail[-1] if tail else f"exit status {rc}"
        except subprocess.TimeoutExpired:
            rc, err = 124, f"timed out after {timeout:.0f} s"
        dur, steal = time.time() - t0, steal_fraction(cpu0, cpu_times())
        status = "ok" if rc == 0 else "FAILED: " + str(err)
        print(f"=== {name}: {status} in {dur:.0f} s (cpu steal {steal})", flush=True)
        runs.append(
            {
                "name": name,
                "argv": argv,
                "rc": rc,
                "duration_s": round(dur, 1),
                "cpu_steal": steal,
                "error": err,
            }
        )
    info = {
        "command": command_line(),
        "quick": quick,
        "duration_s": round(time.time() - started, 1),
        "benchmarks": runs,
    }
    write_json_atomic(out / "run_all.json", portable(info))
    write_text_atomic(report_path, report.render(out, info))
    print(
        f"\nwrote {report_path} ({sum(r['rc'] == 0 for r in runs)}/{len(runs)} benchmarks ok, "
        f"{info['duration_s']:.0f} s); refill docs/ with: "
        f"python benchmarks/report.py --results {out} --docs docs/"
    )
    if any(r["rc"] != 0 for r in runs):
        sys.exit(1)


if __name__ == "__main__":
    main()
