"""The run record is only appended to: lines carry their writer's incarnation, episode numbers
continue from the last line on disk, and a line cut short by a kill is passed over."""

from __future__ import annotations

import io
import json
from pathlib import Path

from common import config as cfgmod
from common.run_record import EpisodeRow, LearnerRow, RunRecord, last_row
from common.wire import EpisodeEnd
from services.report.records import read_episodes


def end(actor: int, episode: int) -> EpisodeEnd:
    return EpisodeEnd(actor, episode, 1, 1.5, False, 0, 10, 100 * episode)


def lines(path: Path) -> list[dict[str, object]]:
    return [json.loads(line) for line in path.read_text().splitlines()]


def test_a_reopened_record_appends_and_numbers_on(tmp_path: Path) -> None:
    config = cfgmod.load(preset="smoke", overrides=[f"run.root_dir={tmp_path}", "run.name=r"])
    first = RunRecord(config, fresh=True, incarnation=11)
    assert (first.last_episode, first.last_learner) == (0, None)
    for k in (1, 2):
        first.episode(EpisodeRow(k, end(0, k), 1.0))
    first.learner(LearnerRow(100, loss=0.5, updates_per_s=9.0, weights_version=20))
    paths = first.paths
    with paths.episodes.open("a") as f:  # killed in the middle of episode 3's line
        f.write('{"episode": 3, "actor": 0, "sco')
    first.close()

    second = RunRecord(config, fresh=False, incarnation=22)
    assert second.last_episode == 2  # the cut line is not an episode
    assert second.last_learner is not None and second.last_learner["weights_version"] == 20
    second.episode(EpisodeRow(second.last_episode + 1, end(1, 1), 2.0))
    second.learner(LearnerRow(50, weights_version=25))  # a resumed learner's starting line
    second.close()

    text = paths.episodes.read_text()
    first_line = EpisodeRow(1, end(0, 1), 1.0).as_dict() | {"incarnation": 11}
    assert text.startswith(json.dumps(first_line) + "\n")
    assert text.splitlines()[2] == '{"episode": 3, "actor": 0, "sco'  # kept, never rewritten
    warn = io.StringIO()
    rows = read_episodes(paths.episodes, warn)
    assert [(r["episode"], r["incarnation"]) for r in rows] == [(1, 11), (2, 11), (3, 22)]
    assert "episodes.jsonl:3: not valid JSON" in warn.getvalue()
    learner = lines(paths.learner)
    assert [(r["update"], r["incarnation"]) for r in learner] == [(100, 11), (50, 22)]
    assert "loss" not in learner[1] and learner[1]["weights_version"] == 25
    third = RunRecord(config, fresh=True, incarnation=33)
    assert third.last_episode == 0 and paths.episodes.read_text() == ""
    third.close()


def test_the_last_row_is_found_behind_a_long_unreadable_tail(tmp_path: Path) -> None:
    path = tmp_path / "x.jsonl"
    assert last_row(path, "episode") is None  # no file yet
    body = ['{"episode": 7}', '{"episode": true}', '["episode", 8]', "not json " * 20]
    path.write_text("\n".join(body[:1] + body[1:] * 400) + '\n{"episode": 9')  # ~80 KB
    assert last_row(path, "episode") == {"episode": 7}
    with path.open("a") as f:
        f.write("}")  # a whole line still without its newline counts: readers take it too
    assert last_row(path, "episode") == {"episode": 9}
    assert last_row(path, "update") is None
