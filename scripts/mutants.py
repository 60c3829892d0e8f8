"""Remove each of the paper's mechanisms from a copy of the package and check that the tests notice.

    python scripts/mutants.py [--only NAME ...] [--tests tests/test_model_*.py ...]

Every mutant is one textual change to a fresh copy of the repository (in a temporary directory). The model
tests then run against that copy (PYTHONPATH puts it before the installed package). A mutant is *caught*
when they fail. The unmutated copy must pass first, so that a failure means the mutation, not the setup.
Prints one line per mutant and exits 1 if any is missed.
"""

from __future__ import annotations

import argparse
import glob
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_TESTS = ("tests/test_model_mechanisms.py", "tests/test_model_intent.py", "tests/test_model_latent.py",
                 "tests/test_model_memory.py", "tests/test_model_backbone.py")

# name -> (file, original text, mutated text): each removes one mechanism of the method section.
MUTANTS: dict[str, tuple[str, str, str]] = {
    "no KL(q||p) in the loss": (
        "compact_agent/model/backbone.py", "loss = l_traj + cfg.lambda_kl * kl + ", "loss = l_traj + "),
    "no commitment loss": (
        "compact_agent/model/backbone.py", "+ cfg.lambda_commit * commit ", ""),
    "Q-former never sees the ego history (noplan == naive)": (
        "compact_agent/model/backbone.py", "self.memory.compress(frame, ego_tok if cfg.qformer_ego else None)",
        "self.memory.compress(frame, None)"),
    "compact acts on the unquantised prior (== compact-cont)": (
        "compact_agent/model/latent.py",
        "            z, idx, vq_loss = self.vq(mu)\n            out.update(code_p=idx, vq_loss_p=vq_loss)",
        "            _, idx, vq_loss = self.vq(mu)\n            z = mu\n            out.update(code_p=idx, vq_loss_p=vq_loss)"),
    "posterior ignores the future trajectory": (
        "compact_agent/model/latent.py", "e = torch.stack([self.accel(", "e = 0 * torch.stack([self.accel("),
    "backbone uses unscaled positions": (
        "compact_agent/model/backbone.py", "positions = torch.cat([self.memory.positions, tail])",
        "positions = torch.arange(self.memory.n_tokens + len(tail), dtype=torch.float32)"),
    "no RoPE in the Q-former": (
        "compact_agent/model/memory.py", "rots = [self.rot_q, torch.cat([self.rot_in, unrotated])]",
        "rots = [torch.zeros_like(self.rot_q) + torch.tensor([1.0, 0.0]), "
        "torch.cat([torch.zeros_like(self.rot_in) + torch.tensor([1.0, 0.0]), unrotated])]"),
    "one weight set shared by both MMDiT streams": (
        "compact_agent/model/memory.py", "self.qkv = nn.ModuleList(nn.Linear(d, 3 * d) for _ in range(n_streams))",
        "self.qkv = nn.ModuleList([nn.Linear(d, 3 * d)] * n_streams)"),
    "no re-applied age / camera embeddings": (
        "compact_agent/model/memory.py",
        "x = x.view(n, a, cfg.n_cam, m, -1) + self.sensor[:, None, :] + self.age(ages_t)[:, None, None, :]",
        "x = x.view(n, a, cfg.n_cam, m, -1)"),
    "no time token in the Q-former": (
        "compact_agent/model/memory.py", "cond = [times[k].expand(n, 1, -1)]",
        "cond = [torch.zeros_like(times[k]).expand(n, 1, -1)]"),
    "the intent token does not reach the action": (
        "compact_agent/model/backbone.py", "seq = [mem, ego_tok[:, None], intent[:, None]]",
        "seq = [mem, ego_tok[:, None], torch.zeros_like(intent)[:, None]]"),
}


def _copy(dst: Path) -> None:
    for name in ("compact_agent", "envs", "tests", "recipes", "docs"):
        shutil.copytree(ROOT / name, dst / name, ignore=shutil.ignore_patterns("__pycache__"))
    for name in ("pyproject.toml", "mkdocs.yml"):
        shutil.copy2(ROOT / name, dst / name)


def _run_tests(copy: Path, tests: list[str], timeout: float) -> tuple[bool, float]:
    env = {**os.environ, "PYTHONPATH": f"{copy}{os.pathsep}{copy / 'envs'}", "OMP_NUM_THREADS": "1",
           "MPLBACKEND": "Agg", "SDL_VIDEODRIVER": "dummy", "PYTHONDONTWRITEBYTECODE": "1"}
    t0 = time.perf_counter()
    r = subprocess.run([sys.executable, "-m", "pytest", "-q", "-x", "-p", "no:cacheprovider", *tests],
                       cwd=copy, env=env, capture_output=True, text=True, timeout=timeout)
    return r.returncode == 0, time.perf_counter() - t0


def main(argv: list[str] | None = None) -> int:
    """Apply every mutant (or --only some), print caught / missed, exit 1 if any is missed."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--only", nargs="+", default=None, help="substrings of mutant names to run")
    p.add_argument("--tests", nargs="+", default=list(DEFAULT_TESTS), help="test files run against each mutant")
    p.add_argument("--timeout", type=float, default=600.0, help="seconds per test run")
    args = p.parse_args(argv)
    tests = [t for pattern in args.tests for t in sorted(glob.glob(pattern, root_dir=ROOT)) or [pattern]]
    chosen = {k: v for k, v in MUTANTS.items() if args.only is None or any(s in k for s in args.only)}
    with tempfile.TemporaryDirectory(prefix="mutants-") as tmp:
        base = Path(tmp) / "base"
        _copy(base)
        ok, sec = _run_tests(base, tests, args.timeout)
        if not ok:
            print(f"the unmutated copy fails {tests}: fix that first", file=sys.stderr)
            return 2
        print(f"unmutated: tests pass ({sec:.0f} s)")
        missed = []
        for i, (name, (rel, old, new)) in enumerate(chosen.items()):
            copy = Path(tmp) / f"m{i}"
            _copy(copy)
            f = copy / rel
            text = f.read_text()
            if text.count(old) != 1:
                print(f"STALE  {name}: the original text occurs {text.count(old)} times in {rel}")
                missed.append(name)
                continue
            f.write_text(text.replace(old, new))
            passed, sec = _run_tests(copy, tests, args.timeout)
            print(f"{'MISSED' if passed else 'caught'} {name} ({sec:.0f} s)", flush=True)
            if passed:
                missed.append(name)
            shutil.rmtree(copy)
    print(f"{len(chosen) - len(missed)}/{len(chosen)} mutants caught")
    return 1 if missed else 0


if __name__ == "__main__":
    sys.exit(main())
