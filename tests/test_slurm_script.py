"""``tfd slurm``'s pure parts, without a cluster: the batch script (its lines and the rules
between options) and the restart rules of an actor task, the latter also with real child
processes under :func:`services.slurm.task.keep`. The job on a real Slurm cluster is
tests/slurm."""

from __future__ import annotations

import shlex
import sys
from pathlib import Path

import pytest

from common import config as cfgmod
from services.cli import main
from services.slurm.job import Head, actor_endpoint, credentials
from services.slurm.restart import RestartPolicy, describe
from services.slurm.script import JobSpec, render, time_s
from services.slurm.task import keep


def spec(**fields: object) -> JobSpec:
    base: dict[str, object] = {"run": "exp1", "actors": 8, "shared_dir": "/shared/tfd"}
    return JobSpec(**{**base, **fields})  # type: ignore[arg-type]


def sbatch(text: str) -> list[str]:
    return [line.split("#", 2)[1].removeprefix("SBATCH ").strip() for line in text.splitlines()
            if line.startswith("#SBATCH")]  # fmt: skip


def test_time_limits_are_read_as_slurm_writes_them() -> None:
    assert time_s("00:10:00") == 600
    assert time_s("24:00:00") == 86_400
    assert time_s("1-02:03:04") == 86_400 + 2 * 3600 + 3 * 60 + 4
    for bad in ("10", "1:00", "00:61:00", "00:10:00:00"):
        with pytest.raises(ValueError, match="--time"):
            time_s(bad)


def test_the_script_is_one_heterogeneous_job_that_stops_cleanly_and_resumes() -> None:
    text = render(spec(actor_nodes=2, time="02:00:00", signal_margin_s=240, gpu=True))
    lines = sbatch(text)
    assert text.startswith("#!/bin/bash\n")
    assert "--requeue" in lines and "--signal=B:TERM@240" in lines and "--time=02:00:00" in lines
    split = lines.index("hetjob")
    head, actors = lines[:split], lines[split + 1 :]
    assert "--nodes=1 --ntasks=1 --cpus-per-task=4" in head and "--gres=gpu:1" in head
    assert actors == ["--nodes=2 --ntasks=8 --cpus-per-task=2"]
    assert "--output=/shared/tfd/exp1/logs/job-%j.out" in head
    command = shlex.split(text.splitlines()[-1])
    assert command[0] == "exec" and command[1] == sys.executable
    assert command[2:6] == ["-m", "services.cli", "slurm", "job"]
    assert command[command.index("--run") + 1] == "exp1" and "--gpu" in command


def test_without_a_gpu_no_gres_and_the_config_flags_go_through_quoted() -> None:
    flags = ("--preset", "smoke", "--set", "run.note=two words")
    text = render(spec(config_flags=flags, partition="cpu", actor_partition="small"))
    lines = sbatch(text)
    assert not any("gres" in line for line in lines)
    assert lines[lines.index("hetjob") + 2] == "--partition=small"
    assert "--partition=cpu" in lines[: lines.index("hetjob")]
    assert shlex.split(text.splitlines()[-1])[-4:] == [
        "--preset",
        "smoke",
        "--set",
        "run.note=two words",
    ]


@pytest.mark.parametrize(
    ("fields", "option"),
    [
        ({"actors": 0}, "--actors"),
        ({"actors": 2, "actor_nodes": 3}, "--actor-nodes"),
        ({"time": "00:02:00", "signal_margin_s": 120}, "--signal-margin"),
        ({"retries": -1}, "--retries"),
        ({"shared_dir": "shared"}, "--shared"),
        ({"run": "a/b"}, "--run"),
        ({"port": 70000}, "--port"),
    ],
)
def test_a_rule_broken_names_its_option(fields: dict[str, object], option: str) -> None:
    with pytest.raises(ValueError, match=option):
        render(spec(**fields))


def test_tfd_slurm_script_prints_it_and_makes_the_logs_folder(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    argv = ["slurm", "script", "--run", "r1", "--actors", "2", "--shared", str(tmp_path)]
    assert main([*argv, "--preset", "smoke"]) == 0
    out = capsys.readouterr().out
    assert "#SBATCH hetjob" in out and (tmp_path / "r1" / "logs").is_dir()
    assert main([*argv, "--actor-nodes", "3"]) == 2
    assert "--actor-nodes 3" in capsys.readouterr().err


def test_restart_rules() -> None:
    policy = RestartPolicy(retries=2, backoff_s=0.5)
    first = policy.on_exit(-9, stopping=False)
    assert first.restart and first.delay_s == 0.5 and "killed by SIGKILL" in first.reason
    assert "restart 1 of 2" in first.reason
    assert policy.on_exit(1, stopping=False).restart
    gave_up = policy.on_exit(1, stopping=False)
    assert not gave_up.restart and gave_up.exit_code == 1 and "gave up after 2" in gave_up.reason
    done = RestartPolicy(retries=2).on_exit(0, stopping=False)
    assert not done.restart and done.exit_code == 0
    for code in (0, -15, 143):  # a clean stop, also by the SIGTERM itself
        assert RestartPolicy(2).on_exit(code, stopping=True).exit_code == 0
    assert RestartPolicy(2).on_exit(-9, stopping=True).exit_code == -9
    assert describe(-9) == "was killed by SIGKILL" and describe(3) == "exited with status 3"


def test_a_task_restarts_a_dying_process_up_to_its_retries(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    starts = tmp_path / "starts"
    dies = f"open({str(starts)!r}, 'a').write('x'); import os; os.kill(os.getpid(), 9)"
    caplog.set_level("INFO", logger="tfd.slurm")
    assert keep([sys.executable, "-c", dies], RestartPolicy(2, backoff_s=0.01), "task 0") == 1
    assert starts.read_text() == "xxx"  # the first start and two restarts
    assert "task 0: the process was killed by SIGKILL; gave up after 2 restarts" in caplog.text
    assert keep([sys.executable, "-c", "pass"], RestartPolicy(2), "task 1") == 0


def test_the_deploy_example_is_what_the_generator_prints() -> None:
    example = Path(__file__).parent.parent / "deploy" / "slurm" / "exp1.sbatch"
    made = spec(
        run="exp1", actors=16, actor_nodes=4, shared_dir="/shared/tfd", gpu=True,
        time="24:00:00", partition="gpu", actor_partition="cpu", head_cpus=8,
        config_flags=("--preset", "paper-4"), python="/shared/tfd/tfdueling/.venv/bin/python",
    )  # fmt: skip
    assert example.read_text() == render(made)


def test_the_job_writes_its_credentials_or_takes_a_given_folder(tmp_path: Path) -> None:
    head = Head("node7", "10.1.2.7")
    folder, listen = credentials(tmp_path / "exp1", "", head, 7555)
    assert folder == tmp_path / "exp1" / "auth" and folder.stat().st_mode & 0o777 == 0o700
    assert listen == "tls/0.0.0.0:7555"  # the router on TLS only, every interface
    actor = (folder / "actor.json5").read_text()
    assert '"tls/10.1.2.7:7555"' in actor  # the actors reach the head at its NodeAddr
    config = cfgmod.load("smoke", None, [f"network.auth_dir={folder}"])
    assert actor_endpoint(config) == "tls/10.1.2.7:7555"
    again, _ = credentials(tmp_path / "exp1", "", Head("node9", "10.1.2.9"), 0)  # a requeue
    assert '"tls/10.1.2.9:' in (again / "actor.json5").read_text()
    given, listen = credentials(tmp_path / "other", str(folder), head, 0)
    assert (given, listen) == (folder, "")  # as it is: its router.json5 says where to listen
    assert not (tmp_path / "other").exists()
