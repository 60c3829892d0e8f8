"""`compact-agent checkpoint check DIR...` verifies checkpoints against their recorded sha256 without loading;
`compact-agent checkpoint seal DIR...` records the sha256 of a trusted checkpoint that has none."""

from __future__ import annotations

import argparse
import sys


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """`checkpoint check DIR...` and `checkpoint seal DIR...`."""
    sub = parser.add_subparsers(dest="action", required=True, metavar="ACTION")
    p = sub.add_parser("check", help="verify every file of checkpoint directories (or run dirs) by sha256")
    p.add_argument("paths", nargs="+", metavar="DIR", help="checkpoint directory, or a run directory (its latest)")
    p = sub.add_parser("seal", help="write checksums.json for checkpoint directories you trust that have none "
                                    "(they must load; one that has checksums is verified, never re-sealed)")
    p.add_argument("paths", nargs="+", metavar="DIR", help="checkpoint directory, or a run directory (its latest)")


def run(args: argparse.Namespace) -> int:
    """Print one line per checkpoint: OK with the files verified (or sealed), or the first problem; exit 1 on any."""
    from pathlib import Path

    from compact_agent.policy.saving import checkpoint_dir

    if args.action == "seal":
        from compact_agent.policy.saving import seal

        for raw in args.paths:  # every path checked before anything is written
            if not Path(raw).is_dir():
                raise FileNotFoundError(f"{raw}: checkpoint directory not found")

        def act(path: Path) -> str:
            return f"checksums.json lists {', '.join(sorted(seal(path)))}"
    else:
        from compact_agent.train.checkpoint import verify_checkpoint

        def act(path: Path) -> str:
            return ", ".join(verify_checkpoint(path))

    bad = 0
    for raw in args.paths:
        path = checkpoint_dir(Path(raw))
        try:
            print(f"OK   {path}: {act(path)}")
        except (ValueError, FileNotFoundError) as exc:
            print(f"FAIL {path}: {exc}", file=sys.stderr)
            bad += 1
    return 1 if bad else 0
