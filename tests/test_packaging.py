"""Shipped recipes as package data (`compact_agent.recipes`) and a wheel that works outside the checkout."""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

from compact_agent.cli import main as cli_main
from compact_agent.cli.recipes import describe
from compact_agent.pretrained import WHEEL, index
from compact_agent.train.recipe import load_recipe
from compact_agent.train.shipped import resolve_recipe, shipped_recipe, shipped_recipes

ROOT = Path(__file__).resolve().parents[1]
RECIPES = ROOT / "recipes"
ENV = "memdrive/OccludedCrossing-v0"


def test_shipped_names_are_the_repository_recipes() -> None:
    names = shipped_recipes()
    assert {"quickstart", "occluded_crossing", "unprotected_left", "all_way_stop"} <= set(names)
    assert names == sorted(p.stem for p in RECIPES.glob("*.yaml"))


@pytest.mark.parametrize("name", ["quickstart", "quickstart.yaml"])
def test_bare_name_resolves_to_the_shipped_recipe(name: str, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.chdir(tmp_path)  # no recipes/ here: the name must come from the package
    found = resolve_recipe(name)
    assert found.read_text() == (RECIPES / "quickstart.yaml").read_text()
    assert load_recipe(found).name == "quickstart"


def test_existing_file_wins_over_a_shipped_name(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    (tmp_path / "quickstart.yaml").write_text("name: mine\n")
    monkeypatch.chdir(tmp_path)
    assert Path(resolve_recipe("quickstart.yaml")) == Path("quickstart.yaml")
    assert load_recipe(resolve_recipe("quickstart.yaml")).name == "mine"
    assert load_recipe(resolve_recipe(tmp_path / "quickstart.yaml")).name == "mine"
    assert load_recipe(resolve_recipe("quickstart")).name == "quickstart"  # no file `quickstart`: the shipped one


def test_unknown_name_is_one_line_listing_the_shipped_names(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.chdir(tmp_path)
    with pytest.raises(ValueError, match="'quikstart'") as info:
        resolve_recipe("quikstart")
    message = str(info.value)
    assert "\n" not in message
    assert all(name in message for name in shipped_recipes())
    with pytest.raises(ValueError, match="'nope'"):
        shipped_recipe("nope")


def test_missing_path_is_not_replaced_by_a_shipped_recipe(tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError, match="quickstart.yaml.*occluded_crossing"):
        resolve_recipe(tmp_path / "quickstart.yaml")


def test_load_recipe_reads_a_non_filesystem_traversable(tmp_path: Path) -> None:
    # A package imported from a zip gives Traversables that are not Paths.
    archive = tmp_path / "r.zip"
    with zipfile.ZipFile(archive, "w") as z:
        z.writestr("r.yaml", (RECIPES / "quickstart.yaml").read_text())
    assert load_recipe(zipfile.Path(archive, "r.yaml")).name == "quickstart"


def test_recipes_command_lists_and_prints(capsys: pytest.CaptureFixture[str]) -> None:
    assert cli_main(["recipes"]) == 0
    listing = capsys.readouterr().out
    for name in shipped_recipes():
        line = next(ln for ln in listing.splitlines() if ln.startswith(name + " "))
        assert describe((RECIPES / f"{name}.yaml").read_text()) in line
    assert "the occluded_crossing recipe cut to minutes" in listing  # quickstart's first comment line
    assert cli_main(["recipes", "occluded_crossing"]) == 0
    assert capsys.readouterr().out == (RECIPES / "occluded_crossing.yaml").read_text()


def test_recipes_command_unknown_name(capsys: pytest.CaptureFixture[str]) -> None:
    assert cli_main(["recipes", "nope"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "'nope'" in err and "quickstart" in err


def test_train_takes_a_shipped_name(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                    capsys: pytest.CaptureFixture[str]) -> None:
    monkeypatch.chdir(tmp_path)
    # The recipe is found by name and checked (bad key refused) before any work.
    assert cli_main(["train", "quickstart", "--out", str(tmp_path / "run"), "--set", "bc.stepz=3"]) == 2
    assert "bc.stepz" in capsys.readouterr().err
    assert not (tmp_path / "run").exists()
    assert cli_main(["train", "quikstart", "--out", str(tmp_path / "run")]) == 2
    assert "occluded_crossing" in capsys.readouterr().err


def test_describe_takes_the_first_comment_line() -> None:
    assert describe("name: x\n#  First.\n# Second.\n") == "First."
    assert describe("name: x\n") == ""


# What `pip wheel .` reads from the checkout (pyproject's readme, package-dir sources, license files).
_SOURCES = ("pyproject.toml", "README.md", "compact_agent", "envs", "recipes")
# Sized to run in seconds: tiny model (the e2e tests' TINY_MODEL), 2 episodes, 2 BC steps, no DAgger/PPO.
_TINY = ["model.history=8", "model.levels=[[2,16],[2,4],[4,1]]", "model.ego_history=4", "dataset.episodes=2",
         "dataset.workers=1", "bc.steps=2", "bc.batch=2", "bc.T=8", "bc.warmup=1", "bc.log_every=1",
         "dagger.rounds=0", "ppo.frames=0", "eval.episodes=1", "eval.workers=1", "eval.baselines=[]", "threads=1"]


def _run(args: list[str], cwd: Path, python: Path, rc: int = 0) -> subprocess.CompletedProcess[str]:
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"} | {"OMP_NUM_THREADS": "1"}
    proc = subprocess.run([str(python), *args], cwd=cwd, env=env, capture_output=True, text=True, timeout=300)
    assert proc.returncode == rc, f"{args}: exit {proc.returncode}\n{proc.stdout}\n{proc.stderr}"
    return proc


def _fresh_venv(root: Path, wheel: Path) -> Path:
    """A new virtualenv holding only our wheel; the dependencies (torch & co., gigabytes, no network here) come
    from the test interpreter's site-packages through a .pth path line. A path line does not run that
    directory's own .pth files, so the checkout's editable-install finder stays out."""
    import sysconfig

    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(root)], check=True, timeout=120)
    python = root / "bin" / "python"
    site = Path(subprocess.run([str(python), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
                               check=True, capture_output=True, text=True).stdout.strip())
    subprocess.run([sys.executable, "-m", "pip", "install", "--no-deps", "-q", "--target", str(site), str(wheel)],
                   check=True, capture_output=True, timeout=300)
    (site / "zz_dependencies.pth").write_text(sysconfig.get_paths()["purelib"] + "\n")
    return python


def test_wheel_works_outside_the_checkout(tmp_path: Path) -> None:
    """Built, installed in a fresh venv and run outside the checkout (~30 CPU-s): the shipped recipes and
    policies, a tiny training run, an evaluation and the README's python snippets."""
    # Build from a copy: `pip wheel` writes build/ and *.egg-info next to pyproject.toml.
    src = tmp_path / "src"
    src.mkdir()
    ignore = shutil.ignore_patterns("__pycache__", "*.pyc")
    for name in [*_SOURCES, *(p.name for p in ROOT.glob("LICEN[CS]E*"))]:
        if (ROOT / name).is_dir():
            shutil.copytree(ROOT / name, src / name, ignore=ignore)
        else:
            shutil.copy2(ROOT / name, src / name)
    subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q", str(src),
                    "-w", str(tmp_path / "dist")], check=True, capture_output=True, timeout=300)
    (wheel,) = (tmp_path / "dist").glob("compact_agent-*.whl")
    names = zipfile.ZipFile(wheel).namelist()
    assert {f"compact_agent/recipes/{n}.yaml" for n in shipped_recipes()} <= set(names)
    assert "compact_agent/pretrained/index.json" in names
    assert {n.split("/")[2] for n in names if n.endswith("/model.safetensors")} == set(WHEEL)
    assert wheel.stat().st_size < 10e6, f"wheel is {wheel.stat().st_size / 1e6:.1f} MB; expected under 10 MB"
    python = _fresh_venv(tmp_path / "venv", wheel)
    work = tmp_path / "work"  # outside the checkout: no recipes/ and no sources in reach
    work.mkdir()

    where = json.loads(_run(["-c", "import json, compact_agent, memdrive; "
                                   "print(json.dumps([compact_agent.__file__, memdrive.__file__]))"], work, python).stdout)
    assert all(Path(p).is_relative_to(tmp_path / "venv") for p in where), where

    research = next(n for n in sorted(index()) if n not in WHEEL)
    err = _run(["-m", "compact_agent.cli", "pretrained", research], work, python, rc=2).stderr
    assert "not in the wheel" in err and f"checkpoint:compact_agent/pretrained/{research}" in err
    listing = _run(["-m", "compact_agent.cli", "recipes"], work, python).stdout
    assert "quickstart" in listing and "occluded_crossing" in listing
    # The quickstart finds its default recipe in the package (it used to look for <site>/../recipes/).
    err = _run(["-m", "compact_agent.quickstart", "--out", str(tmp_path / "qs"), "--set", "bc.stepz=3"], work, python,
               rc=2).stderr
    assert "bc.stepz" in err and "does not exist" not in err
    run = tmp_path / "run"
    _run(["-m", "compact_agent.cli", "train", "quickstart", "--out", str(run), "--no-progress",
          *(a for kv in _TINY for a in ("--set", kv))], work, python)
    assert (run / "checkpoints" / "final" / "model.safetensors").is_file()
    out = tmp_path / "eval.json"
    _run(["-m", "compact_agent.cli", "eval", "--env", ENV, "--policy", f"checkpoint:{run / 'checkpoints' / 'final'}",
          "--episodes", "1", "--expert", "none", "--no-progress", "--json", str(out)], work, python)
    assert json.loads(out.read_text())["episodes"] == 1
    # The README's python snippets, as a new user pastes them into one script, run from the wheel.
    blocks = re.findall(r"```python\n(.*?)```", (ROOT / "README.md").read_text(), flags=re.S)
    (work / "readme.py").write_text("\n".join(blocks))
    printed = _run(["readme.py"], work, python).stdout
    assert "arrived:" in printed and printed.strip().splitlines()[-1] in ("0.0", "1.0")
