"""`tfd report`: Table 1 statistics on hand-made episode logs, the record reader, the figures."""

from __future__ import annotations

import io
import json
import re
from collections.abc import Sequence
from pathlib import Path

import cv2
import numpy as np
import pytest

from common import config as cfgmod
from services.report import plots
from services.report.records import EvalCurve, ReportError, RunLog, read_eval, read_run
from services.report.stats import moving_average, success_counts, table1_stats
from services.report.table import markdown, summarise
from tests.conftest import tfd


def successes_at(n: int, *blocks: range) -> list[bool]:
    """``n`` episodes, successful exactly at the positions in ``blocks``."""
    hits = {k for block in blocks for k in block}
    return [k in hits for k in range(n)]


def write_run(
    folder: Path,
    successes: Sequence[bool],
    scores: Sequence[float] | None = None,
    preset: str | None = None,
    robots: int = 3,
) -> Path:
    """A run folder as the trainer leaves it: episodes.jsonl (and config.toml from ``preset``)."""
    folder.mkdir(parents=True, exist_ok=True)
    scores = scores if scores is not None else [float(k) for k in range(len(successes))]
    with (folder / "episodes.jsonl").open("w") as f:
        for k, (ok, score) in enumerate(zip(successes, scores, strict=True)):
            row = {"episode": k + 1, "robots": robots, "score": score, "success": ok, "steps": 9}
            f.write(json.dumps(row) + "\n")
    if preset is not None:
        (folder / "config.toml").write_text(cfgmod.to_toml(cfgmod.load(preset=preset)))
    return folder


def read(folder: Path) -> RunLog:
    return read_run(str(folder), io.StringIO())


# --- the statistics -------------------------------------------------------------------------------


def test_success_count_is_a_trailing_window() -> None:
    # window 2 over T F T T: [T] 1, [T F] 1, [F T] 1, [T T] 2
    assert success_counts([True, False, True, True], window=2).tolist() == [1, 1, 1, 2]
    # 150 successes, window 100: k + 1 until the window is full, then 100
    counts = success_counts([True] * 150)
    assert counts[:100].tolist() == list(range(1, 101)) and set(counts[100:].tolist()) == {100}


def test_run_shorter_than_100_episodes() -> None:
    # F T T F T -> counts 0 1 2 2 3 (the window never fills); Max 3 at position 4.
    # The window [4-500, 4+500) is clipped to [0, 5): Avg = (0+1+2+2+3)/5 = 8/5 = 1.6;
    # Var = (0+1+4+4+9)/5 - 1.6**2 = 3.6 - 2.56 = 1.04
    counts = success_counts([False, True, True, False, True])
    assert counts.tolist() == [0, 1, 2, 2, 3]
    s = table1_stats(counts)
    assert (s.max, s.peak, s.start, s.stop) == (3, 4, 0, 5)
    assert s.avg == pytest.approx(1.6) and s.var == pytest.approx(1.04)


def test_window_clipped_at_the_start_and_max_reached_twice() -> None:
    # 1,500 episodes, successes at positions 0-99 and 1000-1099. Counts: k+1 for k < 100 (100 at
    # k = 99); 199-k for 100 <= k <= 198; 0 for 199..999; k-999 up to 100 at k = 1099 (twice!).
    # The FIRST max is m = 99: window [99-500, 99+500) = [-401, 599) -> [0, 599), 599 episodes.
    # In it: sum = (1+..+100) + (99+..+1) = 5050 + 4950 = 10000;
    #        sum of squares = (1²+..+100²) + (1²+..+99²) = 338350 + 328350 = 666700.
    counts = success_counts(successes_at(1500, range(100), range(1000, 1100)))
    assert counts[99] == counts[1099] == 100
    s = table1_stats(counts)
    assert (s.max, s.peak, s.start, s.stop) == (100, 99, 0, 599)
    assert s.avg == pytest.approx(10000 / 599)  # 16.69
    assert s.var == pytest.approx(666700 / 599 - (10000 / 599) ** 2)  # 834.32
    # the second max would give [599, 1500): Avg 10000/901; it must not be used
    assert s.avg != pytest.approx(10000 / 901)


def test_window_clipped_at_the_end() -> None:
    # 700 episodes, successes at 600-699: counts 0 until 599, then k-599, so Max 100 at m = 699
    # (the last). Window [199, 1199) -> [199, 700): 501 episodes, of which 100 nonzero (1..100):
    # sum 5050, sum of squares 338350.
    s = table1_stats(success_counts(successes_at(700, range(600, 700))))
    assert (s.max, s.peak, s.start, s.stop) == (100, 699, 199, 700)
    assert s.avg == pytest.approx(5050 / 501)  # 10.08
    assert s.var == pytest.approx(338350 / 501 - (5050 / 501) ** 2)  # 573.75


def test_window_of_1000_inside_the_run() -> None:
    # 2,000 episodes, successes at 600-699: counts rise 1..100 (k = 600..699) and fall 99..1
    # (k = 700..798). m = 699, window [199, 1199): exactly 1,000 episodes.
    # Avg = (5050 + 4950) / 1000 = 10; Var = (338350 + 328350) / 1000 - 10² = 666.7 - 100 = 566.7
    s = table1_stats(success_counts(successes_at(2000, range(600, 700))))
    assert (s.max, s.peak, s.start, s.stop) == (100, 699, 199, 1199)
    assert s.avg == pytest.approx(10.0) and s.var == pytest.approx(566.7)


def test_first_maximum_with_small_windows() -> None:
    # T T T F F F F T T T with a window of 3: counts 1 2 3 2 1 0 0 1 2 3; Max 3 at 2 and at 9.
    # Table window 4 around m = 2: [0, 4) -> 1 2 3 2: Avg 2, Var (1+0+1+0)/4 = 0.5.
    # (Around m = 9 it would be [7, 10) -> 1 2 3: Var 2/3.)
    pattern = [True] * 3 + [False] * 4 + [True] * 3
    counts = success_counts(pattern, window=3)
    assert counts.tolist() == [1, 2, 3, 2, 1, 0, 0, 1, 2, 3]
    s = table1_stats(counts, window=4)
    assert (s.peak, s.start, s.stop, s.avg, s.var) == (2, 0, 4, 2.0, 0.5)


def test_moving_average() -> None:
    # window 2: 1, (1+2)/2, (2+3)/2, (3+4)/2, (4+5)/2
    assert moving_average([1.0, 2.0, 3.0, 4.0, 5.0], window=2).tolist() == [1, 1.5, 2.5, 3.5, 4.5]
    # default 1,000 over 0, 1, 2, ...: mean of 0..k = k/2 until k = 999, then of k-999..k = k-499.5
    avg = moving_average(np.arange(1500.0))
    assert avg[10] == pytest.approx(5.0) and avg[998] == pytest.approx(499.0)
    assert avg[999] == pytest.approx(499.5) and avg[1499] == pytest.approx(999.5)


# --- reading run records --------------------------------------------------------------------------


def test_episodes_are_ordered_by_their_number(tmp_path: Path) -> None:
    rows = [(3, False, 3.0), (1, True, 1.0), (2, False, 2.0)]  # as several actors may interleave
    lines = [json.dumps({"episode": e, "success": ok, "score": sc}) for e, ok, sc in rows]
    (tmp_path / "episodes.jsonl").write_text("\n".join(lines) + "\n")
    log = read_run(str(tmp_path), io.StringIO())
    assert log.episode.tolist() == [1, 2, 3]
    assert log.success.tolist() == [True, False, False] and log.score.tolist() == [1.0, 2.0, 3.0]


def test_malformed_lines_are_reported_with_file_and_line_and_skipped(tmp_path: Path) -> None:
    good = {"episode": 1, "success": True, "score": 2.5}
    lines = [
        json.dumps(good),  # 1
        "{not json",  # 2
        "[1, 2]",  # 3
        json.dumps({"episode": 3, "score": 1.0}),  # 4: no success
        json.dumps({"episode": 4, "success": "yes", "score": 1.0}),  # 5
        json.dumps({"episode": 5, "success": False, "score": "x"}),  # 6
        json.dumps({**good, "episode": 7, "success": False}),  # 7
        "",  # 8: a blank line is not an error
        json.dumps({"success": True, "score": 1.0}),  # 9: no episode number
    ]
    path = tmp_path / "episodes.jsonl"
    path.write_text("\n".join(lines) + "\n")
    err = io.StringIO()
    log = read_run(str(tmp_path), err)
    assert log.episode.tolist() == [1, 7] and log.success.tolist() == [True, False]
    reported = err.getvalue().splitlines()
    assert [line.split(": ", 1)[0] for line in reported] == [
        f"{path}:{n}" for n in (2, 3, 4, 5, 6, 9)
    ]
    assert "not valid JSON" in reported[0] and "not a JSON object" in reported[1]
    assert "'success'" in reported[2] and "'success'" in reported[3]
    assert "'score'" in reported[4] and "'episode'" in reported[5]


def test_hostile_lines_are_skipped_not_fatal(tmp_path: Path) -> None:
    good = json.dumps({"episode": 1, "success": True, "score": 2.5})
    lines = [
        good,  # 1
        "[" * 100_000 + "]" * 100_000,  # 2: nested past the parser's recursion limit
        '{"episode": 2, "success": true, "score": 1' + "0" * 400 + "}",  # 3: beyond a float
        json.dumps({"episode": 2**64, "success": True, "score": 1.0}),  # 4: beyond int64
    ]
    path = tmp_path / "episodes.jsonl"
    path.write_text("\n".join(lines) + "\n")
    err = io.StringIO()
    log = read_run(str(tmp_path), err)
    assert log.episode.tolist() == [1]
    reported = err.getvalue().splitlines()
    assert [line.split(": ", 1)[0] for line in reported] == [f"{path}:{n}" for n in (2, 3, 4)]
    assert "'score'" in reported[1] and "'episode'" in reported[2]


def test_figure_names_never_collide() -> None:
    from services.report.command import _stems

    assert _stems(["run", "run", "run-2", "a b"]) == ["run", "run-2", "run-2-2", "a_b"]


def test_a_run_still_being_written(tmp_path: Path) -> None:
    path = tmp_path / "episodes.jsonl"
    done = json.dumps({"episode": 1, "success": True, "score": 1.0})
    path.write_text(done + "\n" + '{"episode": 2, "success": tr')  # the writer is mid-line
    err = io.StringIO()
    log = read_run(str(tmp_path), err)
    assert log.episode.tolist() == [1]
    assert err.getvalue().startswith(f"{path}:2: unfinished last line")
    # once the line is complete (even before its newline) it counts
    path.write_text(done + "\n" + json.dumps({"episode": 2, "success": False, "score": 0.5}))
    err = io.StringIO()
    assert read_run(str(tmp_path), err).episode.tolist() == [1, 2] and err.getvalue() == ""


def test_a_flood_of_bad_lines_is_summarised(tmp_path: Path) -> None:
    path = tmp_path / "episodes.jsonl"
    path.write_text("garbage\n" * 25 + json.dumps({"episode": 1, "success": True, "score": 0}))
    err = io.StringIO()
    assert read_run(str(tmp_path), err).episode.size == 1
    lines = err.getvalue().splitlines()
    assert len(lines) == 21 and lines[-1] == f"{path}: 5 more malformed lines skipped"


def test_variant_and_robots_from_config_else_from_episodes(tmp_path: Path) -> None:
    log = read(write_run(tmp_path / "a", [True], preset="paper-4-tfddqn"))
    assert (log.variant, log.robots, log.name) == ("tfddqn", 4, "a")
    log = read(write_run(tmp_path / "b", [True], robots=2))
    assert (log.variant, log.robots) == ("unknown", 2)


def test_missing_or_empty_run_is_an_error_naming_the_path(tmp_path: Path) -> None:
    path = tmp_path / "episodes.jsonl"
    with pytest.raises(ReportError, match=re.escape(f"{path}: no such file")):
        read_run(str(tmp_path), io.StringIO())
    (tmp_path / "episodes.jsonl").write_text("")
    with pytest.raises(ReportError, match="no episodes"):
        read_run(str(tmp_path), io.StringIO())


def test_eval_file_must_hold_a_cumulative_curve(tmp_path: Path) -> None:
    good = tmp_path / "e.json"
    good.write_text(json.dumps({"cumulative": [0, 1, 1], "variant": "tfdueling", "robots": 4}))
    assert read_eval(str(good)) == EvalCurve(str(good), "tfdueling", 4, [0, 1, 1])
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"successes": 3}))
    with pytest.raises(ReportError, match="bad.json: no 'cumulative'"):
        read_eval(str(bad))


# --- the table and the figures --------------------------------------------------------------------


def test_table_sits_beside_the_paper(tmp_path: Path) -> None:
    ours = read(write_run(tmp_path / "x", [True, False], preset="paper-3-tfdueling"))
    other = read(write_run(tmp_path / "y", [True], preset="paper-3-tdueling"))
    text = markdown([summarise(ours), summarise(other)])
    rows = [line for line in text.splitlines() if line.startswith(("| x ", "| y "))]
    # x: counts 1 1 -> Max 1, Avg 1, Var 0; the paper's 3-robot TFDueling is 94 / 86.73 / 13.81
    assert rows[0] == "| x | tfdueling | 3 | 2 | 1 | 94 | 1.00 | 86.73 | 0.00 | 13.81 | 1 | 1-2 |"
    assert rows[1] == "| y | tdueling | 3 | 1 | 1 | — | 1.00 | — | 0.00 | — | 1 | 1-1 |"


def distinct_colours(path: Path) -> int:
    image = cv2.imread(str(path))
    assert image is not None, f"{path} does not decode as an image"
    return len(np.unique(image.reshape(-1, 3), axis=0))


def test_plots_are_drawn(tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    n = 1500
    log = RunLog(
        path="r", name="r", variant="tfdueling", robots=3,
        episode=np.arange(1, n + 1), score=rng.normal(0, 10, n),
        success=rng.random(n) < np.linspace(0, 0.9, n),
    )  # fmt: skip
    curve = EvalCurve("e.json", "tfdueling", 4, list(np.cumsum(rng.random(100) < 0.7).tolist()))
    paths = [
        plots.plot_training(summarise(log), tmp_path / "fig6.png"),
        plots.plot_success_counts([log, log], tmp_path / "fig7.png"),
        plots.plot_eval([curve], tmp_path / "fig8.png"),
    ]
    for path in paths:
        assert path.stat().st_size > 10_000
        assert distinct_colours(path) > 20  # curves, text and axes, not a blank canvas


# --- the command ----------------------------------------------------------------------------------


def test_report_command_end_to_end(tmp_path: Path) -> None:
    # run a: 2,000 episodes, successes at 600-699 -> Max 100, Avg 10, Var 566.7 (see above)
    a = write_run(tmp_path / "a", successes_at(2000, range(600, 700)), preset="paper-3-tfdueling")
    # run b: F T T F T -> Max 3, Avg 1.6, Var 1.04 (see above); no config.toml
    b = write_run(tmp_path / "b", [False, True, True, False, True], robots=2)
    ev = tmp_path / "eval.json"
    ev.write_text(json.dumps({"successes": 2, "episodes": 3, "cumulative": [1, 1, 2],
                              "variant": "tfdueling", "robots": 4, "checkpoint": "c"}))  # fmt: skip
    out_dir = tmp_path / "report"
    out = tfd("report", str(a), str(b), "--out", str(out_dir), "--json", "--eval", str(ev))
    assert out.returncode == 0, out.stderr
    data = json.loads(out.stdout)
    assert list(data) == [str(a), str(b)]
    assert {k: data[str(a)][k] for k in ("max", "avg", "var", "episodes")} == {
        "max": 100, "avg": 10.0, "var": 566.7, "episodes": 2000
    }  # fmt: skip
    assert data[str(a)]["paper"] == {"max": 94, "avg": 86.73, "var": 13.81}
    row_b = data[str(b)]
    assert (row_b["max"], row_b["episodes"]) == (3, 5)
    assert (row_b["variant"], row_b["robots"]) == ("unknown", 2)
    assert row_b["avg"] == pytest.approx(1.6) and row_b["var"] == pytest.approx(1.04)
    assert row_b["paper"] is None
    written = sorted(p.name for p in out_dir.iterdir())
    assert written == ["fig6-a.png", "fig6-b.png", "fig7.png", "fig8.png", "table1.md"]
    assert all(f"wrote {out_dir / name}" in out.stderr for name in written)
    table = (out_dir / "table1.md").read_text()
    assert "| a | tfdueling | 3 | 2000 | 100 | 94 | 10.00 | 86.73 | 566.70 | 13.81 |" in table


def test_report_command_table_and_a_missing_run(tmp_path: Path) -> None:
    a = write_run(tmp_path / "a", [True, True], preset="paper-2-tfdqn")
    missing = tmp_path / "nope"
    out = tfd("report", str(missing), str(a), "--out", str(tmp_path / "out"))
    assert out.returncode == 2  # a run could not be read ...
    assert f"{missing / 'episodes.jsonl'}: no such file" in out.stderr
    assert "Traceback" not in out.stderr
    # ... the other one is still reported, beside the paper's 2-robot TFDQN (98 / 89.60 / 9.56)
    assert "| a | tfdqn | 2 | 2 | 2 | 98 | 1.50 | 89.60 | 0.25 | 9.56 | 2 | 1-2 |" in out.stdout
    assert (tmp_path / "out" / "table1.md").read_text() == out.stdout
    nothing = tfd("report", "--out", str(tmp_path / "out2"))
    assert nothing.returncode == 2 and "RUN_DIR" in nothing.stderr
