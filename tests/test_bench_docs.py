"""docs/benchmarks.md is data: exactly what ``tfd bench docs`` makes of bench/results/, every row
from a kept ``--json`` result whose ``meta`` block says where it came from."""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest

from bench import docs, harness
from tests.conftest import tfd


def test_the_benchmarks_page_is_what_the_kept_results_make() -> None:
    results = docs.read_results(docs.RESULTS)
    assert {r.bench for r in results} >= {"env", "learner", "replay"}
    assert docs.PAGE.read_text() == docs.render(results), (
        "docs/benchmarks.md has drifted from bench/results/: run `tfd bench docs`"
    )
    out = tfd("bench", "docs", "--check")
    assert out.returncode == 0, out.stderr


def test_the_meta_block_names_the_cpu_flags_that_decide_a_precision(tmp_path: Path) -> None:
    cpuinfo = tmp_path / "cpuinfo"
    cpuinfo.write_text(
        "processor\t: 0\nmodel name\t: Example CPU @ 2.0GHz\n"
        "flags\t\t: fpu sse2 avx2 avx512f avx512_bf16 amx_tile amx_bf16\n\n"
        "processor\t: 1\nmodel name\t: Example CPU @ 2.0GHz\nflags\t\t: fpu\n"
    )
    model, flags = harness.cpu_model_and_flags(cpuinfo)
    assert model == "Example CPU @ 2.0GHz"
    assert flags == ["amx_bf16", "amx_tile", "avx512_bf16", "avx512f"]
    assert harness.cpu_model_and_flags(tmp_path / "missing")[1] == []


def test_a_result_without_meta_is_refused_naming_the_file(tmp_path: Path) -> None:
    results = tmp_path / "results"
    results.mkdir()
    bare = results / "env-2026-01-01-abc1234.json"
    bare.write_text(json.dumps({"robots": {"2": {"steps_per_s": 50.0}}}))
    out = tfd("bench", "docs", "--results", str(results), "--out", str(tmp_path / "page.md"))
    assert out.returncode == 2
    assert str(bare) in out.stderr and "no `meta` block" in out.stderr
    assert not (tmp_path / "page.md").exists()


def test_a_result_is_kept_only_under_the_name_its_meta_makes(tmp_path: Path) -> None:
    meta = {k: "x" for k in docs.META_KEYS} | {
        "commit": "abc1234", "date": "2026-01-02T03:04:05Z", "command": "tfd bench e2e --hosts 3"
    }  # fmt: skip
    wrong = tmp_path / "e2e-2026-01-02-abc1234.json"
    wrong.write_text(json.dumps({"meta": meta}))
    with pytest.raises(docs.ResultError, match=r"e2e-2026-01-02-abc1234\.json.*e2e-hosts-"):
        docs.read_result(wrong)
    kept = docs.add(wrong, tmp_path / "results")
    assert kept.name == "e2e-hosts-2026-01-02-abc1234.json"
    assert docs.add(wrong, tmp_path / "results").name == "e2e-hosts-2026-01-02-abc1234-2.json"
    assert [r.bench for r in docs.read_results(tmp_path / "results")] == ["e2e-hosts"] * 2


def test_a_bench_run_is_kept_and_cited_with_its_command_and_machine(tmp_path: Path) -> None:
    note = "a test run"
    out = tfd(
        "bench", "env", "--robots", "2", "--steps", "3", "--rounds", "1", "--json",
        "--note", note,
    )  # fmt: skip
    assert out.returncode == 0, out.stderr
    run = tmp_path / "run.json"
    run.write_text(out.stdout)
    data = json.loads(out.stdout)
    meta = data["meta"]
    assert set(docs.META_KEYS) <= set(meta) and meta["note"] == note
    shown = "tfd bench env --robots 2 --steps 3 --rounds 1 --json"  # the note is listed apart
    assert meta["command"] == f"{shown} --note '{note}'"
    assert re.fullmatch(r"\d{4}-\d{2}-\d{2}T\d{2}:\d{2}:\d{2}Z", meta["date"])
    assert meta["cores"] >= 1 and meta["commit"]

    results, page = tmp_path / "results", tmp_path / "page.md"
    out = tfd("bench", "docs", "--add", str(run), "--results", str(results), "--out", str(page))
    assert out.returncode == 0, out.stderr
    kept = results / f"env-{meta['date'][:10]}-{meta['commit']}.json"
    assert kept.read_text() == run.read_text()
    text = page.read_text()
    row = next(line for line in text.splitlines() if line.startswith(f"| [{kept.stem}]"))
    two = data["robots"]["2"]
    figure = f"{two['steps_per_s']:,.1f} vs {two['bare_steps_per_s']:,.1f} ({two['ratio']:.3f})"
    assert figure in row
    assert f"`{shown}`" in row and f"`{meta['host']}`" in row
    assert f"`{meta['commit']}`" in row and meta["date"][:10] in row
    assert f": {note}" in text and f"- `{meta['host']}`: {meta['cpu']}" in text

    check = ("bench", "docs", "--check", "--results", str(results), "--out", str(page))
    assert tfd(*check).returncode == 0
    page.write_text(text.replace(kept.stem, "edited by hand", 1))
    stale = tfd(*check)
    assert stale.returncode == 1 and str(page) in stale.stderr


def test_a_ray_engine_run_has_its_own_table_of_ratios(tmp_path: Path) -> None:
    def layout(engine: str, steps: float, fed: float, resident: float) -> dict[str, object]:
        return {
            "engine": engine, "actor_steps_per_s": steps,
            "learner_fed_updates_per_s": fed, "learner_resident_updates_per_s": resident,
        }  # fmt: skip

    rounds = [
        {"tfd_up": layout("tfd up", 20.0, 30.0, 40.0), "ray": layout("ray", 19.0, 27.0, 40.0)},
        {"tfd_up": layout("tfd up", 22.0, 32.0, 40.0), "ray": layout("ray", 21.0, 31.0, 40.0)},
    ]
    meta = {**harness.run_meta(), "command": "tfd bench e2e --engine ray --rounds 2 --json"}
    ratios = {"actor_steps_per_s": 40 / 42, "learner_fed_ratio": (27 + 31) / (30 + 32)}
    run = tmp_path / "run.json"
    run.write_text(json.dumps({"meta": meta, "window_s": 60, "rounds": rounds, "ratios": ratios}))
    kept = docs.add(run, tmp_path / "results")
    assert kept.name.startswith("e2e-engine-")
    page = docs.render(docs.read_results(tmp_path / "results"), tmp_path)
    assert "## `tfd bench e2e --engine`" in page
    row = next(line for line in page.splitlines() if line.startswith(f"| [{kept.stem}]"))
    assert "| 2 x 60 |" in row
    assert "20.0 vs 21.0 (0.952)" in row  # Ray's mean vs tfd up's, and the kept ratio
    assert "0.725 vs 0.775 (0.935)" in row


def test_every_kept_run_the_docs_show_is_in_the_repo_and_makes_its_table(tmp_path: Path) -> None:
    """A run of docs/runs/ that docs/reproducing.md shows is kept whole: ``tfd report`` on it
    makes the very table1.md kept beside it, and the figure the page links is there."""
    page = (docs.PAGE.parent / "reproducing.md").read_text()
    shown = sorted(set(re.findall(r"docs/runs/([\w.-]+)", page)))
    assert shown, "docs/reproducing.md shows no kept run"
    for run in shown:
        folder = docs.PAGE.parent / "runs" / run
        out = tfd("report", str(folder), "--out", str(tmp_path / run))
        assert out.returncode == 0, out.stderr
        made = (tmp_path / run / "table1.md").read_text()
        assert made == (folder / "report" / "table1.md").read_text(), f"{run}: run tfd report"
        assert (folder / "report" / f"fig6-{run}.png").exists()
