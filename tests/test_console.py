"""What `tfd up` and `tfd join` print: the progress line, supervisord's news in our words, the
stop summary and the last-heard rule, by value; then a real stack under a real terminal."""

from __future__ import annotations

import fcntl
import io
import os
import pty
import re
import signal
import struct
import subprocess
import sys
import termios
import threading
import time
from pathlib import Path
from typing import Any

import pyte
import pytest
import zenoh

from bench.harness import free_port
from common import config as cfgmod
from common.bus import session_config
from common.run_record import RunPaths
from common.wire import Keys, LearnerStatus, encode
from services.console import EpisodeWindow, Progress, Screen
from services.console_events import Programs, stop_summary
from services.heard import Hearing, Row
from services.logs import interleave
from services.status_watch import watched
from services.up import figures, format_status
from tests.conftest import actor_status, tfd
from tests.test_fuzz import supervised_pids
from tests.test_up import QUICK, wait_for

T0 = "2026-01-02 03:04:05,000"
RUN = "console-test"


def reading(actors: list[tuple[int, int, float]], inserted: int, updates: int) -> dict[str, Any]:
    """A status dict as `tfd status --json` has it: actors (id, env_steps, steps_per_s)."""
    return {
        "run": "r", "alive": [], "heard_s": {},
        "actors": [
            {"id": i, "env_steps": n, "steps_per_s": r, "episodes": 1} for i, n, r in actors
        ],
        "replay": {"size": inserted, "inserted": inserted, "insert_per_s": 9.0},
        "learner": {"updates": updates, "updates_per_s": 2.0, "weights_version": updates // 5,
                    "episodes": 3, "lag_versions_p95": 1.0, "lag_s_p95": 2.5},
    }  # fmt: skip


def test_the_progress_line_gives_rates_over_the_interval_and_counts_on_across_a_restart() -> None:
    p, window = Progress(), EpisodeWindow()
    first = p.lines(5.0, reading([(0, 100, 20.0), (1, 50, 10.0)], 120, 10), window, [])
    assert first == [
        "0:05 env 150 steps (30.0/s, 2 actors) | replay 120 (9.0/s in) | learner 10 updates "
        "(2.0/s) | weights v2, policy lag p95 1.0 versions, 2.5 s | episodes 3, no episode "
        "ended yet"
    ]
    for success in (True, False, False, True):
        window.add(success)
    # 10 s later: actor 0 went on by 200, actor 1 restarted and took 30 steps since
    second = p.lines(15.0, reading([(0, 300, 20.0), (1, 30, 3.0)], 1120, 60), window, ["x down"])
    assert second == [
        "0:15 env 380 steps (23.0/s, 2 actors) | replay 1,120 (100.0/s in) | learner 60 updates "
        "(5.0/s) | weights v12, policy lag p95 1.0 versions, 2.5 s | episodes 4, 2 successes in "
        "the last 4",
        "  not well: x down",
    ]


def test_the_episode_window_holds_the_last_hundred() -> None:
    window = EpisodeWindow()
    for k in range(150):
        window.add(k >= 120)  # the last 30 succeed
    assert window.text() == "30 successes in the last 100" and window.seen == 150


def test_on_a_terminal_the_block_is_redrawn_in_place_and_events_stay_above_it() -> None:
    out = io.StringIO()
    screen = Screen(out, tty=True, width=40)
    screen.progress(["0:01 env 1 steps", "  not well: a"])
    screen.event(["actor-0 exited"])
    screen.progress(["0:02 env 2 steps"])
    screen.progress(["0:03 env 3 steps and a line far too long for forty columns"])
    term = pyte.Screen(40, 6)
    pyte.Stream(term).feed(out.getvalue().replace("\n", "\r\n"))  # a tty's ONLCR
    rows = [r.rstrip() for r in term.display]
    assert rows[:3] == ["actor-0 exited", "0:03 env 3 steps and a line far too lo…", ""]


def test_elsewhere_every_block_and_event_is_a_plain_line() -> None:
    out = io.StringIO()
    screen = Screen(out, tty=False)
    screen.progress(["0:01 env 1 steps"])
    screen.event(["actor-0 exited"])
    screen.progress(["0:02 env 2 steps", "  not well: a"])
    screen.close()
    assert out.getvalue() == "0:01 env 1 steps\nactor-0 exited\n0:02 env 2 steps\n  not well: a\n"


def programs(tmp_path: Path) -> Programs:
    names = {"router": 10, "replay": 20, "learner": 30, "actor-0": 40}
    return Programs(RunPaths(tmp_path / "r"), names, lambda n: [f"last of {n}"], 60.0)


def test_supervisords_lines_become_exits_restarts_and_the_stop_in_our_words(
    tmp_path: Path,
) -> None:
    p = programs(tmp_path)
    said = [
        p.on_line(0, f"{T0} INFO spawned: 'actor-0' with pid 11"),  # a first start: nothing
        *(p.on_line(0, f"{T0} INFO success: {n} entered RUNNING state, process has stayed up "
                       "for > than 2 seconds (startsecs)") for n in p.priority),
        p.on_line(0, f"{T0} WARN exited: actor-0 (terminated by SIGKILL; not expected)"),
        p.on_line(0, f"{T0} INFO spawned: 'actor-0' with pid 12"),
        p.on_line(0, f"{T0} CRIT Supervisor is running as root."),  # not news: nothing
        p.on_line(1, f"{T0} INFO waiting for actor-0, router, replay, learner to die"),
        p.on_line(4, f"{T0} INFO waiting for actor-0, router, replay, learner to die"),
        p.on_line(5, f"{T0} INFO stopped: actor-0 (terminated by SIGKILL)"),
        p.on_line(6, f"{T0} INFO waiting for router, replay, learner to die"),
        p.on_line(9, f"{T0} INFO waiting for router, replay to die"),  # learner stopped at once
    ]  # fmt: skip
    log = tmp_path / "r" / "logs" / "actor-0.log"
    assert [line for lines in said for line in lines] == [
        "all 4 services running",
        "actor-0 exited (killed by SIGKILL); supervisord starts it again",
        f"  the last lines of its log, {log}:",
        "  | last of actor-0",
        "  the whole log: tfd logs actor-0 --run r",
        "actor-0 restarted (pid 12)",
        "stopping: waiting for actor-0 (at most 60 s more, then killed); then learner, replay, "
        "router",
        "actor-0 stopped (killed by SIGKILL)",
        "stopping: waiting for learner (at most 60 s more, then killed); then replay, router",
        "stopping: waiting for replay (at most 60 s more, then killed); then router",
    ]
    assert p.troubles() == ["actor-0 restarting"]  # spawned, not yet RUNNING
    p.on_line(7, f"{T0} INFO success: actor-0 entered RUNNING state, process has stayed up")
    assert p.troubles() == []
    p.on_line(7, f"{T0} INFO exited: replay (exit status 1; not expected)")
    p.on_line(8, f"{T0} INFO gave up: learner entered FATAL state, too many start retries too "
                 "quickly")  # fmt: skip
    assert p.troubles() == ["replay restarting", "learner stopped for good (FATAL)"]


def test_the_stop_summary_says_what_each_service_kept(tmp_path: Path) -> None:
    paths = RunPaths(tmp_path)
    logs = {
        "replay": f"{T0} tfd.replay INFO stopped: snapshot of 12345 transitions in 0.20 s",
        "learner": f"{T0} tfd.learner INFO stopped at update 678; checkpoint written",
        "actor-0": f'{T0} x WARNING 3 chunks unacknowledged: kept in /s/a.spool for the next '
                   'start\n{"chunks_sent": 41, "env_steps": 900}',
        "actor-1": "",
        "router": "",
    }  # fmt: skip
    assert stop_summary(paths, logs) == [
        "stopped; kept:",
        "  actor-0: 41 chunks delivered, 3 kept in /s/a.spool for the next start",
        "  actor-1: no final counters",
        f"  learner: checkpoint at update 678, {paths.checkpoint}",
        f"  replay: snapshot of 12,345 transitions, {paths.replay_snapshot}",
    ]


def test_silence_is_named_by_how_long_it_lasted_against_the_lease() -> None:
    h = Hearing(lease_s=10.0)
    both = {"actor/0", "actor/1", "actor/2"}
    h.on_status(0.0, alive=both, answered=both, ago={"actor/2": 0.5})
    assert h.rows(0.0)["actor/2"] == Row("up", 0.5)
    # actor/0 is cut off (its token stays until the lease), actor/1 killed (token gone at once)
    h.on_status(4.0, alive={"actor/0", "actor/2"}, answered={"actor/2"})
    rows = h.rows(4.0)
    assert (rows["actor/0"], rows["actor/1"]) == (Row("not answering", 4.0), Row("gone", 4.0))
    h.on_status(11.0, alive={"actor/2"}, answered={"actor/2"})  # the lease passed: token gone
    rows = h.rows(11.0)
    assert rows["actor/0"] == Row("unreachable", 11.0) and rows["actor/1"] == Row("gone", 11.0)
    assert h.troubles(11.0) == [
        "actor/0 unreachable, last heard 11 s ago",
        "actor/1 gone, last heard 11 s ago",
    ]
    h.on_status(12.0, alive=both, answered=both)  # back
    assert h.troubles(12.0) == [] and rows["actor/2"].text() == "heard 0.0 s ago"


def test_tfd_logs_interleaves_by_time_and_keeps_unstamped_lines_with_theirs() -> None:
    merged = interleave({
        "replay": ["2026-01-01 00:00:01,000 a", "2026-01-01 00:00:03,000 c"],
        "actor-0": ["2026-01-01 00:00:02,000 b", "Traceback: b's", '{"chunks_sent": 1}'],
    })  # fmt: skip
    assert list(merged) == [
        "replay  | 2026-01-01 00:00:01,000 a",
        "actor-0 | 2026-01-01 00:00:02,000 b",
        "actor-0 | Traceback: b's",
        'actor-0 | {"chunks_sent": 1}',
        "replay  | 2026-01-01 00:00:03,000 c",
    ]


PROGRESS = re.compile(r"^\d+:\d\d env ([\d,]+) steps \(")


class Terminal:
    """A real pseudo-terminal running a command, read into a terminal emulator (pyte) by a
    thread: what a person at the terminal would see."""

    def __init__(self, argv: list[str], columns: int = 250, rows: int = 60) -> None:
        self.master, slave = pty.openpty()
        fcntl.ioctl(slave, termios.TIOCSWINSZ, struct.pack("HHHH", rows, columns, 0, 0))
        self.screen = pyte.Screen(columns, rows)
        self._stream = pyte.ByteStream(self.screen)
        self._lock = threading.Lock()

        def controlling_tty() -> None:  # after setsid: the pty becomes its terminal
            fcntl.ioctl(0, termios.TIOCSCTTY, 0)

        self.proc = subprocess.Popen(
            argv, stdin=slave, stdout=slave, stderr=slave, start_new_session=True,
            preexec_fn=controlling_tty,  # noqa: PLW1509
        )  # fmt: skip
        os.close(slave)
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        while True:
            try:
                data = os.read(self.master, 65536)
            except OSError:  # the terminal's last process is gone
                return
            if not data:
                return
            with self._lock:
                self._stream.feed(data)

    def rows(self) -> list[str]:
        with self._lock:
            return [row.rstrip() for row in self.screen.display]

    def text(self) -> str:
        return "\n".join(r for r in self.rows() if r)

    def ctrl_c(self) -> None:
        os.write(self.master, b"\x03")


def progress_rows(rows: list[str]) -> list[int]:
    """The env-step figures of the progress lines on the screen."""
    return [int(m[1].replace(",", "")) for r in rows if (m := PROGRESS.match(r))]


def own_steps(text: str) -> list[int]:
    """The env steps of the plain progress lines that show one actor stepping (tfd join's)."""
    lines = [m for ln in text.splitlines() if (m := PROGRESS.match(ln)) and ", 1 actor)" in ln]
    return [n for m in lines if (n := int(m[1].replace(",", ""))) > 0]


@pytest.mark.cluster
def test_tfd_up_on_a_terminal_shows_progress_a_killed_actor_and_the_stop(tmp_path: Path) -> None:
    """One stack: `tfd up` (one actor) under a pseudo-terminal, and `tfd join` (one more actor)
    piped to a file: the progress line within 30 s, redrawn in place, its figures growing; a
    SIGKILLed actor named with its restart; Ctrl-C's stop summary; the join's plain lines."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    quick = [*QUICK, "viewer.enabled=false", "run.progress_s=2"]
    sets = [arg for item in quick for arg in ("--set", item)]
    up = [sys.executable, "-m", "services.cli", "up", "--preset", "smoke", "--actors", "1"]
    up += ["--run", RUN, "--connect", endpoint, "--set", f"run.root_dir={tmp_path / 'a'}", *sets]
    started = time.monotonic()
    term = Terminal(up)
    joined = tmp_path / "join.out"
    with open(joined, "wb") as out:
        join = subprocess.Popen(
            [sys.executable, "-m", "services.cli", "join", "--connect", endpoint, "--run", RUN,
             "--actors", "1", "--set", f"run.root_dir={tmp_path / 'b'}", "--set",
             "run.progress_s=2"],
            stdout=out, stderr=subprocess.STDOUT,
        )  # fmt: skip
    conf = tmp_path / "a" / RUN / "supervisord.conf"
    try:
        wait_for(term.rows, progress_rows, 30, "no progress line within 30 s of the start")
        assert time.monotonic() - started < 30
        # (a screen read between a redraw's erase and its new line shows no progress line)
        first = wait_for(term.rows, lambda r: max(progress_rows(r), default=0) > 0, 120,
                         "the progress line's env steps stayed at 0")  # fmt: skip
        before = max(progress_rows(first))
        grown = wait_for(term.rows, lambda r: max(progress_rows(r), default=0) > before, 60,
                         "the progress line's env steps did not grow")  # fmt: skip
        assert len(progress_rows(grown)) == 1, "the progress line is redrawn in place"
        # the joined actor claims its id first: the lowest free one, 0 while actor-0 is down
        plain = wait_for(
            lambda: joined.read_text(errors="replace"), lambda t: len(own_steps(t)) >= 2, 90,
            "tfd join printed no progress lines of its actor stepping",
        )  # fmt: skip
        pids = supervised_pids(conf)
        os.kill(int(pids["actor-0"]), signal.SIGKILL)
        said = wait_for(term.text, lambda t: "actor-0 restarted (pid" in t, 60,
                        "the console did not say the killed actor's restart")  # fmt: skip
        assert "actor-0 exited (killed by SIGKILL); supervisord starts it again" in said
        assert f"the whole log: tfd logs actor-0 --run {RUN}" in said
        wait_for(term.rows, lambda r: any(x.startswith("  not well: ") and (
                 "actor-0 restarting" in x or "actor/0 gone" in x) for x in r), 30,
                 "the progress block did not name the restarting actor")  # fmt: skip
        wait_for(term.rows, lambda r: progress_rows(r) and not any("not well" in x for x in r),
                 60, "the restarted actor did not answer again")  # fmt: skip
        join.send_signal(signal.SIGTERM)  # both stops at once: the join's actor goes first
        term.ctrl_c()
        assert join.wait(timeout=90) == 0
        assert term.proc.wait(timeout=120) == 0
        summary = wait_for(term.text, lambda t: "stopped; kept:" in t, 10, "no stop summary")
    finally:
        for proc in (join, term.proc):
            if proc.poll() is None:
                proc.kill()
        subprocess.run(["pkill", "-9", "-f", f"{RUN}/config.toml"], check=False)
        print(term.text())
        print(joined.read_text(errors="replace") if joined.exists() else "")
    assert "stopping: SIGTERM to every service" in summary
    assert re.search(r"learner: checkpoint at update \d+", summary), summary
    assert re.search(r"replay: snapshot of [\d,]+ transitions", summary), summary
    assert re.search(r"actor-0: [\d,]+ chunks delivered", summary), summary
    assert "CRIT" not in summary
    text = joined.read_text()
    assert "\x1b" not in text and "\r" not in text, "piped: plain lines, no redraws"
    steps = own_steps(plain)
    assert steps == sorted(steps), steps
    assert "stopped; kept:" in text and re.search(r"actor-0: [\d,]+ chunks delivered", text)


def test_a_watch_names_each_row_by_when_it_was_last_heard() -> None:
    s: dict[str, Any] = {
        "run": "r", "alive": ["actor/0", "learner/0"], "silent": [], "unreadable": [],
        "actors": [figures(actor_status(0, 10, 1, 1, 1.0))],
        "learner": figures(LearnerStatus(120, 4, 2.0, 3, 0.5, 1.0)),
        "heard_s": {"actor/0": 0.2, "learner/0": 0.3},
    }  # fmt: skip
    h = Hearing(lease_s=10.0)
    watched(s, h, 100.0)
    # 12 s on: the actor's host was cut off; its token went at the lease, its figures with it
    later = {**s, "alive": ["learner/0"], "actors": [], "heard_s": {"learner/0": 0.1}}
    lines = format_status(watched(later, h, 112.0)).splitlines()
    assert lines[1].endswith("policy lag not measured yet; heard 0.1 s ago"), lines
    assert "actor/0: unreachable, last heard 12 s ago" in lines
    once = format_status(s).splitlines()  # a one-shot tfd status: this ask's reply times
    assert once[1].endswith("; heard 0.3 s ago") and once[2].endswith("; heard 0.2 s ago")


def test_tfd_logs_prints_one_log_or_all_and_names_a_missing_one(tmp_path: Path) -> None:
    run = tmp_path / "r"
    (run / "logs").mkdir(parents=True)
    (run / "logs" / "learner.log").write_text(f"{T0} learner line\n")
    (run / "supervisord.log").write_text("2026-01-02 03:04:04,000 INFO spawned\n")
    where = ["--run", "r", "--set", f"run.root_dir={tmp_path}"]
    both = tfd("logs", *where, timeout=60)
    assert both.returncode == 0, both.stderr
    assert both.stdout.splitlines() == [
        "supervisord | 2026-01-02 03:04:04,000 INFO spawned",
        f"learner     | {T0} learner line",
    ]
    assert tfd("logs", "learner", *where, timeout=60).stdout == f"{T0} learner line\n"
    missing = tfd("logs", "actor-7", *where, timeout=60)
    assert missing.returncode != 0
    assert "has no log of 'actor-7'; it has: learner, supervisord" in missing.stderr


def test_a_stop_counts_each_services_wait_from_its_own_sigterm(tmp_path: Path) -> None:
    names = {"actor-0": 40, "actor-1": 40, "learner": 30}
    p = Programs(RunPaths(tmp_path), names, lambda n: [], 60.0)
    said = p.on_line(1, f"{T0} INFO waiting for actor-0, actor-1, learner to die")
    assert said == [
        "stopping: waiting for actor-0, actor-1 (at most 60 s more, then killed); then learner"
    ]
    said = p.on_line(20, f"{T0} INFO waiting for actor-0, learner to die")  # actor-1 stopped
    assert said == ["stopping: waiting for actor-0 (at most 41 s more, then killed); then learner"]


def test_tfd_status_watch_redraws_and_names_a_service_that_stopped_answering(
    tmp_path: Path,
) -> None:
    """A peer on a real router holds actor 9's token and answers its status, then stops
    answering (the token stays, as a cut-off host's does until the lease): the watch, piped,
    prints blocks, first with the actor's row heard, then naming it not answering."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    router = subprocess.Popen(
        [sys.executable, "-m", "services.cli", "router", "--set", f"network.listen={endpoint}"],
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
    )  # fmt: skip
    config = cfgmod.load("smoke", None, [f"run.name={RUN}", f"network.connect={endpoint}"])
    keys, out = Keys(RUN), tmp_path / "watch.out"
    argv = [sys.executable, "-m", "services.cli", "status", "--watch", "--every", "1"]
    argv += ["--run", RUN, "--connect", endpoint]
    watch: subprocess.Popen[bytes] | None = None
    try:
        with zenoh.open(session_config(config.network)) as peer:
            token = peer.liveliness().declare_token(keys.alive("actor", 9))
            reply = encode(actor_status(9, 5, 0, 1, 2.0))
            answers = peer.declare_queryable(
                keys.status("actor", 9), lambda q: q.reply(keys.status("actor", 9), reply)
            )
            with open(out, "wb") as sink:
                watch = subprocess.Popen(argv, stdout=sink, stderr=subprocess.STDOUT)
            wait_for(out.read_text, lambda t: "actor 9: 5 env steps" in t, 60, "no actor row")
            answers.undeclare()  # type: ignore[no-untyped-call]  # zenoh's stub; the token stays
            said = wait_for(out.read_text, lambda t: "actor/9: not answering" in t, 30,
                            "the watch did not name the silent actor")  # fmt: skip
            del token
        watch.send_signal(signal.SIGINT)
        assert watch.wait(timeout=30) == 0
    finally:
        if watch is not None and watch.poll() is None:
            watch.kill()
        router.terminate()
        router.wait(timeout=30)
    blocks = said.split("--- ")[1:]
    assert len(blocks) >= 2 and "\x1b" not in said
    row = next(line for line in said.splitlines() if line.startswith("actor 9: 5 env steps"))
    assert re.search(r"; heard \d+\.\d s ago$", row), row
    assert re.search(r"^actor/9: not answering, last heard \d+\.\d s ago$", said, re.M), said


def test_the_crash_loop_watcher_is_not_a_service_and_its_lines_are_said_as_they_are(
    tmp_path: Path,
) -> None:
    p = programs(tmp_path)
    assert p.on_line(0, f"{T0} INFO waiting for router, crashwatch to die") == [
        "stopping: waiting for router (at most 60 s more, then killed)"
    ]
    assert p.on_line(1, f"{T0} INFO waiting for crashwatch to die") == []
    assert p.on_line(2, f"{T0} INFO stopped: crashwatch (exit status 0)") == []
    line = "tfd up: replay is in a crash loop: it exited 3 times in 600 s; last error: boom"
    assert p.on_line(3, line + "\n") == [line]
