"""``skillmemo-lerobot``: SkillMemo demos to a LeRobotDataset v3.0 and back.

Commands::

    export DEMOS OUT [--fps HZ] [--robot-type ur5e]      demos (MCAP files or a folder) -> a new dataset folder
    import ROOT OUT --task-tokens MAP [--state-key K] [--action-key K] [--no-assume-success]
                                                          a dataset folder -> OUT/demos.mcap
    MAP is JSON ('{"pick the cube": [0]}') or a JSON file holding it.

Example::

    skillmemo-lerobot export runs/smoke/demos/comp1 /data/lerobot/skillmemo_comp1
    skillmemo-lerobot import ~/.cache/huggingface/lerobot/lab/ur5e_pick demos --task-tokens '{"pick the cube": [0]}'
    skillmemo-policy train --demos demos --out run/policy.pt

Exit status: 0 done, 2 bad usage or a bad input (one line on stderr says what).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="skillmemo-lerobot", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="cmd", required=True)
    e = sub.add_parser("export", help="SkillMemo demos -> a LeRobotDataset v3.0 folder")
    e.add_argument("demos", help="an MCAP file or a folder of them")
    e.add_argument("out", help="the dataset folder to create (must not exist)")
    e.add_argument("--fps", type=float, default=None, help="frames per second (default: the demos' control_hz)")
    e.add_argument("--robot-type", default="ur5e", help="info.json robot_type (default ur5e)")
    i = sub.add_parser("import", help="a LeRobotDataset v3.0 folder -> SkillMemo demos")
    i.add_argument("root", help="the dataset folder (meta/info.json inside)")
    i.add_argument("out", help="folder to write demos.mcap into")
    i.add_argument("--task-tokens", required=True, help="task text -> tokens, JSON or a JSON file")
    i.add_argument("--state-key", default="observation.state", help="frame feature used as the observation")
    i.add_argument("--action-key", default="action", help="frame feature used as the action")
    i.add_argument("--assume-success", action=argparse.BooleanOptionalAction, default=True,
                   help="success of an episode that records none (lerobot-record does not): default yes")
    return p


def _token_map(text: str) -> dict:
    path = Path(text)
    raw = path.read_text() if path.is_file() else text
    try:
        m = json.loads(raw)
    except json.JSONDecodeError as e:
        raise ValueError(f"--task-tokens: neither a JSON map nor a file holding one ({e})") from None
    if not isinstance(m, dict) or not all(isinstance(v, list) and all(isinstance(x, int) for x in v) for v in m.values()):
        raise ValueError('--task-tokens: must map each task text to a list of ints, e.g. {"pick the cube": [0]}')
    return m


def main(argv: list[str] | None = None) -> int:
    from skillmemo.protocol.episodes import EpisodeFormatError, read_episodes, write_episodes

    from .lerobot_dataset import export_lerobot, import_lerobot

    args = build_parser().parse_args(argv)
    try:
        if args.cmd == "export":
            info = export_lerobot(read_episodes(args.demos), args.out, fps=args.fps, robot_type=args.robot_type)
            print(f"wrote {info['total_episodes']} episodes, {info['total_frames']} frames at {info['fps']} fps to {args.out}")
        else:
            eps = import_lerobot(args.root, _token_map(args.task_tokens), args.state_key, args.action_key, args.assume_success)
            out = Path(args.out)
            out.mkdir(parents=True, exist_ok=True)
            write_episodes(out / "demos.mcap", eps)
            print(f"read {len(eps)} episodes ({sum(len(e) for e in eps)} frames) into {out / 'demos.mcap'}")
    except (ValueError, FileExistsError, FileNotFoundError, NotADirectoryError, EpisodeFormatError, OSError) as e:
        print(f"skillmemo-lerobot {args.cmd}: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
