"""The quickstart entry point: the reference mode runs every scenario; bad overrides fail before any work."""

from __future__ import annotations

from pathlib import Path

import pytest

from compact_agent import quickstart


def test_reference_mode_runs_every_scenario(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert quickstart.main(["--reference", "--episodes", "1", "--no-gif", "--out", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    for env_id in ("memdrive/AllWayStop-v0", "memdrive/OccludedCrossing-v0", "memdrive/UnprotectedLeft-v0"):
        assert env_id in out
    for policy in quickstart.REFERENCE_POLICIES:
        assert policy in out


def test_bad_override_fails_fast(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert quickstart.main(["--out", str(tmp_path / "q"), "--set", "bc.stepz=3"]) == 2
    assert "bc.stepz" in capsys.readouterr().err
    assert not (tmp_path / "q" / "compact").exists()


def test_format_table_shows_rates_with_intervals() -> None:
    res = {"metrics": {"success_rate": 0.5, "go_sr": None}, "ci95": {"success_rate": [0.25, 0.75]}}
    table = quickstart.format_table({"x": res}, "title")
    assert "50.0 [  25,  75]" in table and "title" in table


def test_pretrained_table_evaluates_the_shipped_policies(capsys: pytest.CaptureFixture[str]) -> None:
    from compact_agent.pretrained import index

    env_id = next(iter(index().values()))["env"]
    tables = quickstart._pretrained_tables([env_id], 2, 100_000, progress=False)
    names = {f"pretrained:{n}" for n, r in index().items() if r["env"] == env_id and r["train_seed"] == 0}
    assert set(tables[env_id]) == names | {"rule-memoryless"}
    assert "shipped pretrained policies" in capsys.readouterr().out
    assert quickstart._pretrained_tables([env_id], 0, 100_000, progress=False) == {}


def test_a_tiny_quickstart_trains_both_variants_at_once_and_prints_the_margins(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    tiny = ["model.history=8", "model.levels=[[2,16],[2,4],[4,1]]", "dataset.episodes=2", "dataset.workers=1",
            "bc.steps=2", "bc.batch=2", "bc.T=8", "bc.warmup=1", "dagger.rounds=1", "dagger.episodes=1",
            "dagger.steps=1", "eval.episodes=2", "eval.batch=2"]
    res = quickstart.quickstart("quickstart", tmp_path, tiny, gif=False, progress=False, pretrained_episodes=0)
    out = capsys.readouterr().out
    table = res["tables"]["memdrive/OccludedCrossing-v1"]
    assert set(table) == {"compact BC+DAgger", "short BC+DAgger", "rule-memoryless"}
    assert "compact BC+DAgger beats short BC+DAgger by" in out and "rule-memoryless by" in out
    assert set(res["margins"]["memdrive/OccludedCrossing-v1"]) == {"short BC+DAgger", "rule-memoryless"}
    assert all((tmp_path / f"{v}.log").is_file() and (tmp_path / v / "summary.json").is_file()
               for v in quickstart.VARIANTS)
    # Run again: the finished runs are reused, nothing trains.
    quickstart.quickstart("quickstart", tmp_path, tiny, gif=False, progress=False, pretrained_episodes=0)
    assert "compact: reusing the finished run" in capsys.readouterr().out


def test_the_margin_line_says_whether_the_target_is_met() -> None:
    d = {"short": {"diff": 0.23, "ci95": [0.12, 0.33]}, "rule-memoryless": {"diff": 0.11, "ci95": [-0.02, 0.23]}}
    line = quickstart.margin_line("compact", d)
    assert "short by +23.0 points [+12.0, +33.0]" in line and line.endswith("not met)")
    d["rule-memoryless"]["diff"] = 0.16
    assert quickstart.margin_line("compact", d).endswith(": met)")
