"""Recipes: bad keys and values are refused before any work, naming the key; --set coerces types."""

from __future__ import annotations

import argparse
from pathlib import Path

import pytest
import yaml

from compact_agent.cli import train as train_cli
from compact_agent.train.recipe import Recipe, load_recipe, parse_recipe, recipe_from_dict

RECIPES = Path(__file__).resolve().parents[1] / "recipes"


def test_defaults_validate() -> None:
    r = parse_recipe({})
    assert isinstance(r, Recipe)
    assert r.env == ["memdrive/OccludedCrossing-v0"]


@pytest.mark.parametrize(
    ("data", "named"),
    [
        ({"bc": {"lrr": 1e-3}}, "bc.lrr"),
        ({"foo": 1}, "foo"),
        ({"bc": {"lr": "fast"}}, "bc.lr"),
        ({"bc": {"steps": 1.5}}, "bc.steps"),
        ({"bc": {"steps": True}}, "bc.steps"),
        ({"bc": {"lr": -1.0}}, "bc.lr"),
        ({"ppo": {"gamma": 1.5}}, "ppo.gamma"),
        ({"ppo": {"minibatch": 10, "slice_len": 4}}, "ppo.minibatch"),
        ({"ppo": {"frames_per_batch": 100, "slice_len": 16, "minibatch": 32}}, "ppo.slice_len"),
        ({"dagger": {"beta": 2}}, "dagger.beta"),
        ({"dagger": {"teacher": "oracle"}}, "dagger.teacher"),
        ({"variant": "huge"}, "variant"),
        ({"env": ["memdrive/Nope-v0"]}, "env[0]"),
        ({"env": 3}, "env"),
        ({"eval": {"seed": 10, "episodes": 5}}, "eval.seed"),  # overlaps dataset seeds [0, 50)
        ({"eval": {"baselines": ["magic"]}}, "eval.baselines[0]"),
        ({"dataset": {"policy": "random"}}, "dataset.policy"),
        ({"bc": 5}, "bc"),
    ],
)
def test_bad_recipe_names_the_key(data: dict, named: str) -> None:
    with pytest.raises(ValueError, match=named.replace("[", r"\[").replace("]", r"\]")):
        parse_recipe(data)


def test_set_overrides_coerce_types() -> None:
    r = parse_recipe({}, ["bc.lr=1e-3", "bc.steps=1e3", "ppo.frames=512", "env=memdrive/AllWayStop-v0",
                          "dagger.rounds=2", "eval.baselines=[rule-history, rule-memoryless]"])
    assert r.bc.lr == pytest.approx(1e-3) and isinstance(r.bc.lr, float)
    assert r.bc.steps == 1000 and isinstance(r.bc.steps, int)
    assert r.ppo.frames == 512
    assert r.env == ["memdrive/AllWayStop-v0"]
    assert r.eval.baselines == ["rule-history", "rule-memoryless"]


@pytest.mark.parametrize(
    ("assignment", "named"),
    [("bc.lrr=1", "bc.lrr"), ("nope=1", "nope"), ("bc.lr.x=1", "bc.lr"), ("bc.lr", "key=value"),
     ("bc.lr=abc", "bc.lr"), ("ppo.frames=-4", "ppo.frames")],
)
def test_bad_set_names_the_key(assignment: str, named: str) -> None:
    with pytest.raises(ValueError, match=named):
        parse_recipe({}, [assignment])


def test_round_trip_through_dict() -> None:
    r = parse_recipe({"bc": {"steps": 7}, "ppo": {"frames": 64, "frames_per_batch": 32, "minibatch": 16}})
    assert recipe_from_dict(r.to_dict()) == r


def test_shipped_recipes_parse() -> None:
    files = sorted(RECIPES.glob("*.yaml"))
    assert {f.name for f in files} >= {"quickstart.yaml", "occluded_crossing.yaml", "unprotected_left.yaml",
                                       "all_way_stop.yaml"}
    for f in files:
        assert yaml.safe_load(f.read_text())  # non-empty
        load_recipe(f)


def test_cli_refuses_bad_recipe_before_any_work(tmp_path: Path) -> None:
    bad = tmp_path / "bad.yaml"
    bad.write_text("name: x\nbc:\n  stepz: 3\n")
    out = tmp_path / "run"
    args = argparse.Namespace(recipe=str(bad), out=str(out), overrides=[], resume=False, no_progress=True,
                              json=None)
    with pytest.raises(ValueError, match="bc.stepz"):
        train_cli.run(args)
    assert not out.exists()  # nothing was created
    good = tmp_path / "good.yaml"
    good.write_text("name: x\n")
    args.recipe, args.overrides = str(good), ["bc.lr=slow"]
    with pytest.raises(ValueError, match="bc.lr"):
        train_cli.run(args)
    assert not out.exists()


def test_cli_missing_recipe_file(tmp_path: Path) -> None:
    args = argparse.Namespace(recipe=str(tmp_path / "none.yaml"), out=None, overrides=[], resume=False,
                              no_progress=True, json=None)
    with pytest.raises(FileNotFoundError, match="none.yaml"):
        train_cli.run(args)


@pytest.mark.parametrize(
    ("model", "named"),
    [({"d_modle": 32}, "model.d_modle"), ({"d_model": "big"}, "model.d_model"), ({"variant": "dense"}, "variant"),
     ({"lambda_kl": -0.5}, "lambda_kl"), ({"levels": [[4, 16], [5, 4]]}, "levels")],
)
def test_bad_model_overrides(model: dict, named: str) -> None:
    with pytest.raises(ValueError, match=named):
        parse_recipe({"model": model})


def test_model_config_takes_the_loss_settings_from_model() -> None:
    from compact_agent.train.recipe import model_config

    r = parse_recipe({"variant": "short", "model": {"d_model": 32, "lambda_kl": 0.3, "horizon": 6}})
    cfg = model_config(r)
    assert (cfg.variant, cfg.d_model, cfg.lambda_kl, cfg.horizon) == ("short", 32, 0.3, 6)
    # Every recipe records its loss settings, at the model's defaults where the file says nothing.
    assert parse_recipe({}).model == {"lambda_kl": 0.1, "lambda_commit": 0.25, "horizon": 8}
    with pytest.raises(ValueError, match="bc.T"):
        parse_recipe({"bc": {"T": 4}})
    # PPO alone trains on whole collected segments: bc.T does not apply.
    assert parse_recipe({"bc": {"steps": 0, "T": 4}, "dagger": {"rounds": 0}}).bc.T == 4


@pytest.mark.parametrize(("old", "new"), [("bc.lambda_kl", "model.lambda_kl"), ("bc.lambda_commit", "model.lambda_commit"),
                                          ("bc.H", "model.horizon")])
def test_moved_loss_keys_are_refused_by_name_and_converted_in_stored_recipes(old: str, new: str) -> None:
    from compact_agent.train.recipe import recipe_from_dict, with_defaults

    section, key = old.split(".")
    with pytest.raises(ValueError, match=f"{old}: moved to {new}"):
        parse_recipe({section: {key: 6}})
    with pytest.raises(ValueError, match=f"--set {old}: moved to {new}"):
        parse_recipe({}, [f"{old}=6"])
    stored = parse_recipe({}).to_dict()
    del stored["model"][new.split(".")[1]]
    stored[section][key] = 6  # as a run written before the move stored it
    assert with_defaults(stored)["model"][new.split(".")[1]] == 6
    assert recipe_from_dict(stored).model[new.split(".")[1]] == 6 and key not in recipe_from_dict(stored).to_dict()["bc"]


def test_shipped_ppo_recipes_start_from_a_matching_pretrained_policy() -> None:
    """The *_ppo recipes fine-tune a shipped policy on the -v1 reward: their init loads into their model."""
    from compact_agent.policy.actor import get_model
    from compact_agent.train.pipeline import build_actor, load_init_weights

    files = sorted(RECIPES.glob("*_ppo.yaml"))
    assert files
    for f in files:
        r = load_recipe(f)
        assert r.init.startswith("pretrained:") and all(e.endswith("-v1") for e in r.env)
        assert (r.bc.steps, r.dagger.rounds) == (0, 0) and r.ppo.frames > 0 and r.ppo.val_episodes > 0
        load_init_weights(get_model(build_actor(r)), r.init)  # raises if the models differ


@pytest.mark.parametrize("value", [0, -0.5, "nan", "inf", "cold", True])
def test_ppo_temperature_must_be_a_finite_positive_number(value: object) -> None:
    assert parse_recipe({"ppo": {"temperature": "0.5"}}).ppo.temperature == 0.5
    with pytest.raises(ValueError, match=r"ppo.temperature: expected (a finite number > 0|a number), got"):
        parse_recipe({"ppo": {"temperature": value}})


def test_ppo_env_kwargs_are_validated_and_reach_only_the_training_envs() -> None:
    """ppo.env_kwargs overrides the scenario config of PPO's training envs (beside ppo.reward); keys the
    scenario refuses, values out of its range and reward terms are refused at parse time, naming the value."""
    from compact_agent.policy.actor import make_actor
    from compact_agent.train.ppo_envs import gym_train_env, make_train_env, train_env_kwargs

    r = parse_recipe({"env": "memdrive/UnprotectedLeft-v1",
                      "ppo": {"env_kwargs": {"yield_prob": 0.25}, "reward": {"wait": 0.0}}})
    assert r.ppo.env_kwargs == {"yield_prob": 0.25}
    inner = gym_train_env(r.env[0], train_env_kwargs(r.ppo))._env.unwrapped
    assert inner.config["yield_prob"] == 0.25 and inner.reward_terms["wait"] == 0.0
    assert gym_train_env(r.env[0])._env.unwrapped.config["yield_prob"] == 0.5
    env = make_train_env(r.env, make_actor(gym_train_env(r.env[0])), seed=0, envs=2,
                         env_kwargs=train_env_kwargs(r.ppo))
    assert all(e._env.unwrapped.config["yield_prob"] == 0.25 for e in env.base_env._envs)
    env.close()
    for bad, match in [({"yield_prb": 0.2}, "ppo.env_kwargs: memdrive/UnprotectedLeft-v1 refuses .*yield_prb"),
                       ({"yield_prob": 3}, "ppo.env_kwargs: .*yield_prob=3 out of range"),
                       ({"reward": {"wait": 0.0}}, "ppo.env_kwargs.reward: reward terms go in ppo.reward")]:
        with pytest.raises(ValueError, match=match):
            parse_recipe({"env": "memdrive/UnprotectedLeft-v1", "ppo": {"env_kwargs": bad}})


def test_ppo_env_kwargs_are_checked_without_building_an_env(monkeypatch: pytest.MonkeyPatch) -> None:
    """The recipe check uses the scenario's class-level config validation (over the id's registered kwargs)."""
    import gymnasium

    def no_make(*args: object, **kwargs: object) -> None:
        raise AssertionError("parse_recipe built an env")

    monkeypatch.setattr(gymnasium, "make", no_make)
    r = parse_recipe({"env": ["memdrive/UnprotectedLeft-v1", "memdrive/UnprotectedLeft-v2"],
                      "ppo": {"env_kwargs": {"yield_prob": 0.25}}})
    assert r.ppo.env_kwargs == {"yield_prob": 0.25}
    with pytest.raises(ValueError, match="memdrive/OccludedCrossing-v1 refuses .*unknown config key"):
        parse_recipe({"env": "memdrive/OccludedCrossing-v1", "ppo": {"env_kwargs": {"yield_prob": 0.25}}})
    # highway-env's `config={...}` is merged as the env merges it; render_mode is not a config key.
    ul = "memdrive/UnprotectedLeft-v1"
    assert parse_recipe({"env": ul, "ppo": {"env_kwargs": {"config": {"yield_prob": 0.3}}}}).ppo.env_kwargs
    with pytest.raises(ValueError, match="yield_prob' given twice"):
        parse_recipe({"env": ul, "ppo": {"env_kwargs": {"config": {"yield_prob": 0.3}, "yield_prob": 0.2}}})
    with pytest.raises(ValueError, match="render_mode is not a scenario config key"):
        parse_recipe({"env": ul, "ppo": {"env_kwargs": {"render_mode": "rgb_array"}}})


def test_scenario_validate_config_equals_the_constructors_config() -> None:
    import gymnasium
    from memdrive.unprotected_left import UnprotectedLeftEnv

    env = gymnasium.make("memdrive/UnprotectedLeft-v1", yield_prob=0.3)
    assert UnprotectedLeftEnv.validate_config({"reward_version": 1, "yield_prob": 0.3}) == env.unwrapped.config
    env.close()
    with pytest.raises(ValueError, match="yield_prob"):
        UnprotectedLeftEnv.validate_config({"yield_prob": -1})


def test_ppo_reward_overrides_are_validated_and_reach_the_training_envs() -> None:
    """ppo.reward overrides terms of PPO's training envs only; unknown terms and non-numbers are refused."""
    from compact_agent.train.ppo_envs import gym_train_env, train_env_kwargs

    r = parse_recipe({"env": "memdrive/OccludedCrossing-v1", "ppo": {"frames": 64, "frames_per_batch": 32,
                                                                     "minibatch": 16, "reward": {"wait": "-0.1"}}})
    assert r.ppo.reward == {"wait": -0.1}
    env = gym_train_env(r.env[0], train_env_kwargs(r.ppo))
    terms = env._env.unwrapped.reward_terms
    assert terms["wait"] == -0.1 and terms["violation"] == -2.5  # the rest stays version 1
    assert gym_train_env(r.env[0])._env.unwrapped.reward_terms["wait"] == -0.03
    with pytest.raises(ValueError, match=r"ppo.reward.waiting: unknown reward term; expected one of \["):
        parse_recipe({"ppo": {"reward": {"waiting": -0.1}}})
    with pytest.raises(ValueError, match="ppo.reward.wait: expected a number, got 'slow'"):
        parse_recipe({"ppo": {"reward": {"wait": "slow"}}})
    with pytest.raises(ValueError, match="ppo.reward.wait: expected a finite number"):
        parse_recipe({"ppo": {"reward": {"wait": "nan"}}})
