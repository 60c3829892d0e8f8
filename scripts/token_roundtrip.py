"""How much of a trajectory its tokens keep: expert trajectories encoded and decoded, per scenario and bin count.

    python scripts/token_roundtrip.py --episodes 100 --seed 1000 --json docs/results/data/token-roundtrip.json

For each scenario, the expert's episodes (seeds `seed`..`seed+episodes-1`) give every full-horizon window of
H + 1 poses (`ego_x`, `ego_y`, `ego_heading` from the info dicts, the initial speed from `ego_speed`). Each window
goes through the unicycle solver alone (continuous controls -> poses) and through the tokenizer fitted on that
scenario's windows with each number of curvature bins (acceleration always uses the 7 action bins). Reports the
average and final displacement error (ADE / FDE) of the decoded poses against the logged ones, in cm
(table `token-roundtrip` of scripts/tables.py, docs/data.md).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SCENARIOS = ("OccludedCrossing", "AllWayStop", "UnprotectedLeft")
BINS = (16, 32, 64, 256)


def windows(env_id: str, episodes: int, seed: int, horizon: int) -> tuple[object, object]:
    """Every full-horizon window of the expert's poses [N, H+1, 3] and its initial speeds [N]."""
    import numpy as np
    import torch

    from compact_agent.runners.rollout import make_env, play, resolve_policy

    env = make_env(env_id)
    policy = resolve_policy("expert", env)
    poses, speeds = [], []
    for i in range(episodes):
        # The reset's info too (its action is None): the trajectory starts at the first pose, as in the datasets.
        track = np.array([[info["ego_x"], info["ego_y"], info["ego_heading"], info["ego_speed"]]
                          for *_, info in play(env, policy, seed + i)])
        for t in range(len(track) - horizon):
            poses.append(track[t:t + horizon + 1, :3])
            speeds.append(track[t, 3])
    env.close()
    return torch.tensor(np.array(poses)), torch.tensor(np.array(speeds))


def roundtrip(env_id: str, episodes: int, seed: int, horizon: int) -> dict[str, object]:
    """ADE / FDE in cm of the continuous solver and of the tokenizer at each bin count, on one scenario."""
    from compact_agent.model.trajectory import (
        TrajectoryTokenizer,
        ade_fde,
        controls_to_poses,
        poses_to_controls,
    )

    poses, v0 = windows(env_id, episodes, seed, horizon)
    # One solve for every bin count: `fit` and `encode` would each solve the same poses again (same dt and solver).
    controls, _ = poses_to_controls(poses, v0=v0)
    cont = ade_fde(controls_to_poses(controls, poses[:, 0], v0), poses)
    out: dict[str, object] = {"windows": int(poses.shape[0]), "continuous_cm": [100 * x for x in cont]}
    for bins in BINS:
        tok = TrajectoryTokenizer(horizon=horizon, n_curv_bins=bins).fit_controls(controls)
        dec = tok.decode(tok.quantize(controls), poses[:, 0], v0)
        out[f"bins_{bins}_cm"] = [100 * x for x in ade_fde(dec, poses)]
    return out


def main(argv: list[str] | None = None) -> int:
    """Measure every scenario and write the JSON."""
    sys.path.insert(0, str(ROOT))
    from compact_agent.io import write_json

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=100)
    ap.add_argument("--seed", type=int, default=1000)
    ap.add_argument("--horizon", type=int, default=8)
    ap.add_argument("--json", type=Path, required=True)
    a = ap.parse_args(argv)
    res = {"episodes": a.episodes, "seed": a.seed, "horizon": a.horizon, "bins": list(BINS), "scenarios": {}}
    for s in SCENARIOS:
        res["scenarios"][s] = r = roundtrip(f"memdrive/{s}-v0", a.episodes, a.seed, a.horizon)
        print(s, r, flush=True)
    write_json(a.json, res)
    return 0


if __name__ == "__main__":
    sys.exit(main())
