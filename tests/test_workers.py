"""The worker pool (compact_agent.runners.workers): a dead worker's tasks run again, results equal a clean run's,
repeated deaths stop with a one-line error, workers use one torch thread; `eval --workers 2` survives a
SIGKILLed worker."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import memdrive
import pytest
from test_reliability_crash import CHILD_ENV, _children

from compact_agent.runners.workers import WorkerDied, run_tasks

ENV = memdrive.ENV_IDS[1]


def _square_or_die(task: tuple[int, str]) -> tuple[int, int]:
    """Square the number; SIGKILL this worker the first time a task names a marker file that is missing."""
    x, marker = task
    if marker and not os.path.exists(marker):
        Path(marker).write_text("died once")
        os.kill(os.getpid(), signal.SIGKILL)
    return x, x * x


def _always_die(task: int) -> int:
    os.kill(os.getpid(), signal.SIGKILL)
    return task


def _threads(task: int) -> int:
    import torch

    return torch.get_num_threads()


def _raise(task: int) -> int:
    raise KeyError(f"task {task}")


def test_a_dead_workers_tasks_run_again_and_results_equal_a_clean_run(tmp_path: Path) -> None:
    marker = str(tmp_path / "died")
    tasks = [(i, marker if i == 5 else "") for i in range(12)]
    got = dict(r for _, r in run_tasks(_square_or_die, tasks, 2))
    assert Path(marker).exists()  # a worker really died
    assert got == {i: i * i for i in range(12)}  # every task once, none lost


def test_repeated_deaths_stop_with_one_line_error() -> None:
    with pytest.raises(WorkerDied, match="died 2 times") as info:
        list(run_tasks(_always_die, [1, 2], 2, restarts=1, what="test worker"))
    assert "\n" not in str(info.value) and "test worker" in str(info.value)


def test_workers_run_torch_with_one_thread_and_task_errors_propagate() -> None:
    assert {r for _, r in run_tasks(_threads, range(4), 2)} == {1}
    with pytest.raises(KeyError, match="task"):
        list(run_tasks(_raise, range(3), 2))


def test_eval_with_two_workers_survives_a_sigkilled_worker(tmp_path: Path) -> None:
    from compact_agent.runners.evaluate import evaluate

    js = tmp_path / "r.json"
    cmd = [sys.executable, "-m", "compact_agent.cli", "eval", "--env", ENV, "--policy", "rule-history",
           "--episodes", "40", "--seed", "7", "--expert", "none", "--workers", "2", "--json", str(js)]
    proc = subprocess.Popen(cmd, env=CHILD_ENV, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    deadline = time.time() + 120
    killed = None
    while time.time() < deadline and killed is None:
        assert proc.poll() is None, proc.stderr.read().decode()[-2000:]  # type: ignore[union-attr]
        # The pool's workers are the children that import the package (not the resource tracker).
        kids = [p for p in _children(proc.pid) if b"spawn_main" in Path(f"/proc/{p}/cmdline").read_bytes()]
        if len(kids) >= 2:
            time.sleep(1.0)  # let them start episodes
            os.kill(kids[0], signal.SIGKILL)
            killed = kids[0]
        time.sleep(0.05)
    assert killed is not None, "no worker processes appeared"
    _, err = proc.communicate(timeout=300)
    assert proc.returncode == 0, err.decode()[-2000:]
    ref = evaluate(ENV, "rule-history", 40, 7, expert=None, progress=False)
    res = json.loads(js.read_text())
    assert [r["seed"] for r in res["records"]] == list(range(7, 47))
    assert res["metrics"] == json.loads(json.dumps(ref["metrics"]))


def test_backend_ray_without_ray_is_a_one_line_error_naming_the_extra(monkeypatch: pytest.MonkeyPatch,
                                                                     capsys: pytest.CaptureFixture[str]) -> None:
    from compact_agent.cli import main

    monkeypatch.setitem(sys.modules, "ray", None)  # `import ray` now raises ImportError, as when not installed
    assert main(["eval", "--env", ENV, "--policy", "rule-history", "--episodes", "1", "--backend", "ray"]) == 1
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and "pip install 'compact-agent[ray]'" in err
    with pytest.raises(ValueError, match="--address 'auto' is for --backend ray"):
        list(run_tasks(_threads, [1], 1, address="auto"))


def test_cli_reports_dead_workers_in_one_line(monkeypatch: pytest.MonkeyPatch,
                                              capsys: pytest.CaptureFixture[str]) -> None:
    import compact_agent.runners.evaluate as ev
    from compact_agent.cli import main

    def dead(*args: object, **kwargs: object) -> None:
        raise WorkerDied("a evaluation worker process died 3 times (killed or out of memory); 2 task(s) unfinished")

    monkeypatch.setattr(ev, "evaluate", dead)
    assert main(["eval", "--env", ENV, "--policy", "rule-history", "--episodes", "1"]) == 1
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and "died 3 times" in err
