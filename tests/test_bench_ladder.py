"""`compact-agent bench ladder`: cells (train + held-out eval), resume, refusal of mixed settings, tables."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import yaml
from test_train_e2e import tiny_recipe

from compact_agent.cli import main as cli_main
from compact_agent.experiments.ladder import cell_recipe, format_summary, run_ladder


@pytest.fixture(scope="module")
def ladder(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path, dict]:
    tmp = tmp_path_factory.mktemp("ladder")
    rec = tiny_recipe(tmp / "unused", bc={"steps": 2}, ppo={"frames": 0})
    recipe = tmp / "tiny.yaml"
    recipe.write_text(yaml.safe_dump(rec))
    out = tmp / "lad"
    summary = run_ladder(recipe, ["short", "compact"], [0], episodes=3, seed=100_000, out=out,
                         baselines=["rule-memoryless"], progress=False, interventions=["remove", "mean"])
    return recipe, out, summary


def test_cells_train_only_variant_and_seed_on_shared_data(ladder: tuple[Path, Path, dict]) -> None:
    recipe, out, summary = ladder
    assert sorted(p.name for p in (out / "cells").iterdir()) == [
        "baseline-expert.json", "baseline-rule-memoryless.json", "compact-s0-intent-mean.json",
        "compact-s0-intent-remove.json", "compact-s0.json", "short-s0.json"]
    runs = {v: json.loads((out / "runs" / f"{v}-s0" / "recipe.json").read_text()) for v in ("short", "compact")}
    a, b = runs["short"], runs["compact"]
    assert a["variant"] == "short" and b["variant"] == "compact"
    assert {k: v for k, v in a.items() if k != "variant"} == {k: v for k, v in b.items() if k != "variant"}
    assert a["dataset"]["root"] == str(out / "data") and a["eval"]["episodes"] == 0
    cell = json.loads((out / "cells" / "compact-s0.json").read_text())
    assert [r["seed"] for r in cell["records"]] == [100_000, 100_001, 100_002]
    cost = cell["cost"]
    assert cost["memory_tokens"] > 0 and cost["parameters"] > 0 and cost["decision_latency_ms"] > 0
    assert cost["train_wall_s"] > 0 and "codebook_active" in " ".join(cost)
    assert json.loads((out / "cells" / "short-s0.json").read_text())["cost"]["history_frames"] == 4


def test_summary_tables(ladder: tuple[Path, Path, dict]) -> None:
    _, out, summary = ladder
    assert summary["reference"] == "compact" and set(summary["paired"]) == {"short"}
    pair = summary["paired"]["short"]["0"]["success_rate"]
    assert pair["n_pairs"] == 3
    md = (out / "summary.md").read_text()
    assert md.strip() == format_summary(summary)
    assert "| short | 0 | 1 / 4 |" in md and "| rule-memoryless |" in md and "compact - variant" in md
    pooled = summary["pooled"]["compact"]["success_rate"]
    assert pooled["n_seeds"] == 1 and pooled["std"] is None
    # Over training seeds: with one seed each the difference is the paired one (same episodes, same means).
    level = summary["seed_level"]["short"]["success_rate"]
    assert level["train_seeds"] == [1, 1] and level["diff"] == pytest.approx(pair["diff"])
    assert "Over training seeds, compact - variant" in md and "| short | 1, 1 |" in md
    # The pooled row counts the trained seeds, also where Go SR is undefined (UnprotectedLeft has no stop sign).
    no_go = json.loads(json.dumps(summary))
    no_go["pooled"]["compact"]["go_sr"] = {"mean": None, "std": None, "n_seeds": 0}
    assert "| compact | 1 |" in format_summary(no_go).split("Pooled over training seeds")[1]


def test_resume_keeps_cells_and_refuses_other_settings(ladder: tuple[Path, Path, dict]) -> None:
    recipe, out, summary = ladder
    before = (out / "cells" / "compact-s0.json").stat().st_mtime_ns
    again = run_ladder(recipe, ["short", "compact"], [0], episodes=3, seed=100_000, out=out,
                       baselines=["rule-memoryless"], resume=True, progress=False, interventions=["remove", "mean"])
    assert (out / "cells" / "compact-s0.json").stat().st_mtime_ns == before  # kept, not recomputed
    assert again["per_seed"]["compact"]["0"]["metrics"] == summary["per_seed"]["compact"]["0"]["metrics"]
    with pytest.raises(ValueError, match="--resume"):
        run_ladder(recipe, ["compact"], [0], episodes=3, seed=100_000, out=out, progress=False)
    with pytest.raises(ValueError, match=r"other settings at \['episodes'\]"):
        run_ladder(recipe, ["compact"], [0], episodes=4, seed=100_000, out=out, resume=True, progress=False)
    with pytest.raises(ValueError, match=r"recipe.bc.steps"):
        run_ladder(recipe, ["compact"], [0], episodes=3, seed=100_000, out=out, resume=True,
                   overrides=["bc.steps=3"], progress=False)
    # How the evaluation is spread (envs in lockstep, processes) is not a setting: the records are equal.
    run_ladder(recipe, ["short", "compact"], [0], episodes=3, seed=100_000, out=out, baselines=["rule-memoryless"],
               resume=True, overrides=["eval.batch=4", "eval.workers=2"], progress=False, interventions=["remove", "mean"])


def test_no_train_summarises_only_complete_cells(ladder: tuple[Path, Path, dict], tmp_path: Path) -> None:
    import shutil

    recipe, shared, summary = ladder
    out = tmp_path / "lad"
    shutil.copytree(shared, out)  # the module's ladder stays as the other tests expect it
    got = run_ladder(recipe, ["short", "compact", "dense"], [0, 1], episodes=3, seed=100_000, out=out,
                     baselines=["rule-memoryless"], resume=True, progress=False, train_missing=False)
    assert got["variants"] == ["short", "compact"]  # dense: no cell; seed 1: no cells
    assert not (out / "runs" / "dense-s0").exists() and not (out / "runs" / "compact-s1").exists()
    assert got["per_seed"]["compact"] == summary["per_seed"]["compact"]
    with pytest.raises(ValueError, match="reference variant 'dense' has no complete cell"):
        run_ladder(recipe, ["dense"], [0], episodes=3, seed=100_000, out=out, baselines=["rule-memoryless"],
                   resume=True, progress=False, train_missing=False)


def test_bad_arguments_are_one_line_errors(tmp_path: Path, ladder: tuple[Path, Path, dict]) -> None:
    recipe = ladder[0]
    assert cli_main(["bench", "ladder", str(recipe), "--variants", "bogus", "--out", str(tmp_path / "x")]) == 2
    with pytest.raises(ValueError, match="more than once"):
        run_ladder(recipe, ["short", "short"], [0], 1, 0, tmp_path / "y", progress=False)
    with pytest.raises(ValueError, match="--reference"):
        run_ladder(recipe, ["short"], [0], 1, 0, tmp_path / "z", reference="dense", progress=False)


def test_cell_recipe_changes_only_variant_seed_data_and_eval(tmp_path: Path) -> None:
    from compact_agent.train.recipe import parse_recipe

    base = parse_recipe(tiny_recipe(tmp_path)).to_dict()
    cell = cell_recipe(base, "dense", 3, tmp_path).to_dict()
    changed = {k for k in base if base[k] != cell[k]}
    assert changed == {"variant", "seed", "dataset", "eval"}


def test_intervention_cells_and_table(ladder: tuple[Path, Path, dict]) -> None:
    _, out, summary = ladder
    cell = json.loads((out / "cells" / "compact-s0-intent-remove.json").read_text())
    assert cell["intent"] == "remove" and [r["seed"] for r in cell["records"]] == [100_000, 100_001, 100_002]
    row = summary["interventions"]["remove"]["0"]
    assert row["paired"]["success_rate"]["n_pairs"] == 3
    assert "| remove | 0 |" in (out / "summary.md").read_text()
    with pytest.raises(ValueError, match="--interventions"):
        run_ladder(ladder[0], ["compact"], [0], 3, 100_000, out, resume=True, interventions=["none"], progress=False)


def test_resume_accepts_a_ladder_started_before_a_recipe_key_existed(ladder: tuple[Path, Path, dict]) -> None:
    recipe, out, _ = ladder
    settings = json.loads((out / "ladder.json").read_text())
    old = json.loads(json.dumps(settings))
    del old["recipe"]["ppo"]["val_episodes"], old["recipe"]["ppo"]["val_seed"]  # as an older release wrote it
    (out / "ladder.json").write_text(json.dumps(old))
    try:
        run_ladder(recipe, ["compact"], [0], episodes=3, seed=100_000, out=out, resume=True, progress=False)
        with pytest.raises(ValueError, match="val_episodes"):  # a changed value is still refused
            run_ladder(recipe, ["compact"], [0], episodes=3, seed=100_000, out=out, resume=True, progress=False,
                       overrides=["ppo.val_episodes=3"])
    finally:
        (out / "ladder.json").write_text(json.dumps(settings))


def test_baseline_cell_files_stay_in_cells(tmp_path: Path) -> None:
    from compact_agent.experiments.ladder import baseline_cell_path

    assert baseline_cell_path(tmp_path, "rule-history") == tmp_path / "cells" / "baseline-rule-history.json"
    a = baseline_cell_path(tmp_path, "sb3:runs/sb3/OccludedCrossing_ppo.zip")
    b = baseline_cell_path(tmp_path, "sb3:other/OccludedCrossing_ppo.zip")
    assert a.parent == b.parent == tmp_path / "cells" and a != b
    assert a.name.startswith("baseline-sb3_runs_sb3_OccludedCrossing_ppo.zip__") and a.suffix == ".json"
