"""The named seed ranges and the v1 recipes: disjoint ranges, refused overlaps, recipes as documented."""

from __future__ import annotations

import json
import re
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
import yaml

from compact_agent.seeds import SEED_RANGES, _check_disjoint, check_seeds, ppo_seed, range_of
from compact_agent.train.recipe import load_recipe, parse_recipe
from compact_agent.train.shipped import shipped_recipe

ROOT = Path(__file__).resolve().parents[1]
V1 = {"occluded_crossing": "OccludedCrossing", "all_way_stop": "AllWayStop", "unprotected_left": "UnprotectedLeft"}


def test_seed_ranges_are_disjoint_and_an_overlap_is_refused() -> None:
    spans = sorted(SEED_RANGES.values(), key=lambda r: r.start)
    assert all(a.stop <= b.start for a, b in zip(spans, spans[1:], strict=False))
    with pytest.raises(ValueError, match="'data' 0..99 and 'report' 50..149 overlap"):
        _check_disjoint({"data": range(0, 100), "report": range(50, 150)})
    assert range_of(300_000) == "report" and range_of(250_000) == "validation" and range_of(500_000) is None


def test_check_seeds_names_the_key_the_range_and_what_was_expected() -> None:
    check_seeds("eval.seed", 300_000, 500, ("test", "report"))
    with pytest.raises(ValueError, match=r"eval.seed: seeds 0..9 \(10 episodes\) start in the 'data' range; "
                                         r"expected all of them inside test 100000..199999 or report"):
        check_seeds("eval.seed", 0, 10, ("test", "report"))
    with pytest.raises(ValueError, match="199990..200009"):  # straddles test and validation
        check_seeds("eval.seed", 199_990, 20, ("test", "report"))
    with pytest.raises(ValueError, match="outside every named range"):
        check_seeds("dataset.seed", 450_000, 1, ("data",))


@pytest.mark.parametrize("key,value,match", [
    ("dataset.seed", 150_000, "dataset.seed: seeds 150000..151999"),
    ("dagger.seed", 0, "dagger.seed"),
    ("ppo.val_seed", 300_000, "ppo.val_seed"),
    ("eval.seed", 250_000, "eval.seed"),
])
def test_a_recipe_whose_seeds_leave_their_range_is_refused(key: str, value: int, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        load_recipe(shipped_recipe("occluded_crossing"), [f"{key}={value}"])


def test_ppo_training_seeds_stay_in_the_ppo_range() -> None:
    ppo = SEED_RANGES["ppo"]
    seeds = {ppo_seed(s, it) for s in (0, 1, 4, 99, 12345) for it in range(0, 200, 7)}
    assert all(ppo.start <= s and s + 100_000 <= ppo.stop for s in seeds)
    assert ppo_seed(0, 0) != ppo_seed(1, 0) != ppo_seed(0, 1)


def test_contracts_page_lists_the_seed_ranges_of_the_code() -> None:
    text = (ROOT / "docs" / "contracts.md").read_text()
    rows = dict(re.findall(r"^\| `(\w+)` \| ([\d,]+)\s*[-–]\s*[\d,]+ \|", text, re.M))
    stops = dict(re.findall(r"^\| `(\w+)` \| [\d,]+\s*[-–]\s*([\d,]+) \|", text, re.M))
    assert set(rows) == set(SEED_RANGES)
    for name, r in SEED_RANGES.items():
        assert int(rows[name].replace(",", "")) == r.start and int(stops[name].replace(",", "")) == r.stop - 1


@pytest.mark.parametrize("name", list(V1))
def test_v1_recipes_run_the_whole_pipeline_and_report_on_the_report_range(name: str) -> None:
    r = load_recipe(shipped_recipe(name))
    version = "-v2" if name == "unprotected_left" else "-v1"  # UnprotectedLeft reads object velocities (trial V)
    assert r.env == [f"memdrive/{V1[name]}{version}"] and r.variant == "compact" and not r.init
    assert r.bc.steps > 0 and r.dagger.rounds == 2 and r.dataset.episodes == 2000
    assert range_of(r.eval.seed) == "report" and r.eval.episodes == 500
    assert r.eval.baselines == ["rule-history", "rule-memoryless"] and r.threads == 1
    if r.ppo.frames:
        assert range_of(r.ppo.val_seed) == "validation" and r.ppo.val_episodes >= 200


def test_the_documented_best_settings_are_in_the_recipe_files() -> None:
    oc = load_recipe(shipped_recipe("occluded_crossing"))
    assert oc.model["levels"] == [[8, 2], [8, 2], [24, 1]]
    assert load_recipe(shipped_recipe("all_way_stop")).model["levels"] == [[8, 2], [8, 2], [24, 1]]  # trial H
    p = oc.ppo
    assert (p.frames // p.frames_per_batch, p.slice_len, p.lr, p.temperature, p.val_metric) == (48, 128, 1e-4, 0.5,
                                                                                              "success_go")
    assert p.reward == {"late": -1.0} and p.privileged_critic and p.envs == 8
    ul = load_recipe(shipped_recipe("unprotected_left"))
    assert ul.dataset.policy == "rule-history" and ul.dagger.teacher == "rule-history"
    assert ul.ppo.temperature == 1.0 and ul.ppo.env_kwargs == {"yield_prob": 0.25}
    q = ul.ppo
    assert (q.frames // q.frames_per_batch, q.slice_len, q.lr, q.privileged_critic, q.val_every) == (48, 128, 1e-4,
                                                                                                   True, 8)


@pytest.mark.parametrize("name", ["occluded_crossing", "unprotected_left"])
def test_ppo_only_recipes_equal_the_pipelines_ppo_phase(name: str) -> None:
    full, alone = load_recipe(shipped_recipe(name)), load_recipe(shipped_recipe(f"{name}_ppo"))
    assert alone.bc.steps == 0 and alone.dagger.rounds == 0 and alone.init.startswith("pretrained:")
    assert (alone.model, alone.ppo, alone.eval, alone.variant) == (full.model, full.ppo, full.eval, full.variant)
    # The PPO-only recipes fine-tune shipped BC + DAgger policies, which read -v1 observations: the same scenario and
    # reward, the pipeline's id or its -v1 twin (unprotected_left trains on -v2, whose object rows add velocities).
    assert alone.env == [e.replace("-v2", "-v1") for e in full.env]
    assert alone.model["lambda_kl"] == 0.1 and alone.model["horizon"] == 8  # the loss settings are model fields


@pytest.mark.parametrize("cell", sorted(p.parent for p in (ROOT / "docs/results/v1").glob("*/s*/recipe.json")),
                         ids=lambda p: f"{p.parent.name}-{p.name}")
def test_the_shipped_recipes_equal_the_ones_their_published_cells_ran(cell: Path) -> None:
    """Each committed v1 cell stored its recipe as it ran (possibly in an older schema): the shipped recipe with
    the cell's two overrides is that recipe, key for key, once the stored one is converted."""
    assert _differences(cell, shipped_recipe) == []


def _differences(cell: Path, recipe_file: Callable[[str], Any]) -> list[Any]:
    """The keys where a cell's stored recipe differs from `recipe_file(name)` with the cell's seed and data root."""
    from compact_agent.train.pipeline import recipe_diff
    from compact_agent.train.recipe import with_defaults

    stored = with_defaults(json.loads((cell / "recipe.json").read_text()))
    loaded = load_recipe(recipe_file(stored["name"]),
                         [f"seed={stored['seed']}", f"dataset.root={stored['dataset']['root']}"])
    return recipe_diff(stored, loaded.to_dict())


REPLACED = ("v1-ul-first", "v1-ul-second", "v1-aws-first")  # folders keeping a replaced recipe file and its cells


@pytest.mark.parametrize("cell", sorted(p.parent for f in REPLACED for p in (ROOT / "docs/results" / f).glob("*/s*/recipe.json")),
                         ids=lambda p: f"{p.parents[1].name}-{p.parent.name}-{p.name}")
def test_a_replaced_recipe_file_equals_the_one_its_cells_ran(cell: Path) -> None:
    """The recipe file kept beside the cells of a replaced recipe is what those cells ran (same check as above)."""
    assert _differences(cell, lambda name: cell.parents[1] / f"{name}.yaml") == []


def test_eval_cli_defaults_to_the_test_range() -> None:
    import argparse

    from compact_agent.runners.evaluate import add_arguments

    parser = argparse.ArgumentParser()
    add_arguments(parser)
    seed = parser.parse_args(["--env", "memdrive/OccludedCrossing-v0", "--policy", "expert"]).seed
    assert range_of(seed) == "test"


def test_every_shipped_recipe_keeps_its_seeds_in_their_ranges() -> None:
    for path in sorted((ROOT / "recipes").glob("*.yaml")):
        parse_recipe(yaml.safe_load(path.read_text()))  # the validator checks every range


def test_removed_ppo_options_are_refused_and_stored_recipes_with_them_off_still_resume() -> None:
    from compact_agent.train.recipe import with_defaults

    with pytest.raises(ValueError, match="unknown recipe key 'ppo.teacher'"):
        parse_recipe({"ppo": {"teacher": "expert"}})
    old = parse_recipe({}).to_dict()
    old["ppo"].update(teacher="", teacher_coef=0.0, teacher_target="action", privileged_aux=0.0)
    assert with_defaults(old) == parse_recipe({}).to_dict()  # a 0.1 run that had them off resumes
    old["ppo"]["privileged_aux"] = 0.5
    with pytest.raises(ValueError, match="ppo.privileged_aux=0.5: this option was removed"):
        with_defaults(old)


@pytest.mark.parametrize("text,match", [("", "is empty"), ("{}\n", "is empty"), ("# only a comment\n", "is empty"),
                                        ("- a\n- b\n", "expected a mapping at the top level, got list"),
                                        ("42\n", "expected a mapping at the top level, got int")])
def test_an_empty_or_non_mapping_recipe_file_is_refused(tmp_path: Path, text: str, match: str) -> None:
    path = tmp_path / "r.yaml"
    path.write_text(text)
    with pytest.raises(ValueError, match=match):
        load_recipe(path)
