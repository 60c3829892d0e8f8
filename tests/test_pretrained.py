"""Shipped pretrained policies: listed, loadable by name everywhere a policy is named, integrity-checked,
and re-evaluating one reproduces its published outcomes episode by episode (first seeds)."""

from __future__ import annotations

import json

import pytest

import compact_agent as ca
from compact_agent.cli import main as cli_main
from compact_agent.pretrained import WHEEL, index, pretrained_dir
from compact_agent.runners import evaluate as ev
from compact_agent.train.checkpoint import verify_checkpoint

NAMES = sorted(index())


def test_index_lists_shipped_policies_with_their_provenance(capsys: pytest.CaptureFixture) -> None:
    assert NAMES, "no pretrained policy ships with the package"
    for name, rec in index().items():
        assert {"env", "variant", "train_seed", "recipe", "commit", "results", "outcomes"} <= set(rec)
        assert len(rec["outcomes"]["success"]) == rec["results"]["episodes"]
        assert verify_checkpoint(pretrained_dir(name)) == ["config.json", "model.safetensors"]
    assert cli_main(["pretrained"]) == 0
    out = capsys.readouterr().out
    assert all(n in out for n in NAMES)
    assert cli_main(["pretrained", NAMES[0], "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["variant"] == index()[NAMES[0]]["variant"]
    assert cli_main(["pretrained", "nope"]) == 2


@pytest.mark.parametrize("name", NAMES)
def test_reevaluating_reproduces_the_published_outcomes(name: str) -> None:
    rec = index()[name]
    n = 10
    res = ev.evaluate(rec["env"], f"pretrained:{name}", episodes=n, seed=rec["results"]["seed"], expert=None,
                      progress=False, batch=n)
    got = "".join("1" if r["success"] else "0" for r in res["records"])
    assert got == rec["outcomes"]["success"][:n]
    assert res["policy"] == f"pretrained:{name}"


def test_load_pretrained_and_unknown_names() -> None:
    actor = ca.load_pretrained(NAMES[0])
    assert sum(p.numel() for p in actor.parameters()) > 0
    with pytest.raises(ValueError, match="unknown pretrained policy"):
        ca.load_pretrained("nope")
    with pytest.raises(ValueError, match="unknown pretrained policy"):
        ev.evaluate(index()[NAMES[0]]["env"], "pretrained:nope", episodes=1, seed=0, progress=False)


def test_the_wheel_ships_only_the_headline_policies_under_10_mb() -> None:
    import tomllib
    from pathlib import Path

    pyproject = tomllib.loads((Path(__file__).parents[1] / "pyproject.toml").read_text())
    globs = pyproject["tool"]["setuptools"]["package-data"]["compact_agent.pretrained"]
    assert {g.split("/")[0] for g in globs if "/" in g} == set(WHEEL) and set(WHEEL) <= set(NAMES)
    size = sum(f.stat().st_size for n in WHEEL for f in Path(str(pretrained_dir(n))).iterdir())
    assert size < 8e6, f"the wheel's policies take {size / 1e6:.1f} MB; the wheel must stay under 10 MB"


def test_a_policy_outside_the_install_is_refused_with_where_to_find_it(monkeypatch: pytest.MonkeyPatch) -> None:
    import compact_agent.pretrained as pretrained

    name = next(n for n in NAMES if n not in WHEEL)
    monkeypatch.setattr(pretrained, "installed", lambda n: n in WHEEL)  # what a wheel install sees
    with pytest.raises(ValueError, match=f"not in the wheel.*checkpoint:compact_agent/pretrained/{name}"):
        pretrained.pretrained_dir(name)
    assert pretrained.pretrained_dir(WHEEL[0]).is_dir()
