"""`mwm data stats`: how a dataset's robot moves (speed and yaw rate per window), as JSON."""

from __future__ import annotations

import json

from mwmjax.commands import options as O


def register(data_sub) -> None:
    """Add `mwm data stats` to the `mwm data` sub-parsers."""
    p = data_sub.add_parser(
        "stats", help="speed and yaw rate of a dataset's trajectories (median and tails), as JSON",
        description="Measure how the robot moves in an NWM-format folder, or in the built-in world's simulated "
                    "operator (--sim): speed and |yaw rate| over every window of --window seconds "
                    "(mwmjax.data.motion). Prints one JSON object.")
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("root", metavar="ROOT", nargs="?", default=None,
                     type=O.existing("dir", "dataset folder", "pass an NWM-format folder or --sim"),
                     help="dataset folder (<root>/<traj>/traj_data.pkl) (default: --sim instead)")
    src.add_argument("--sim", type=int, metavar="SEED", default=None,
                     help="the built-in world's simulated operator, this trajectory seed (default: ROOT instead)")
    p.add_argument("--split", default=None, help="split name or traj_names.txt path (default: every trajectory folder)")
    p.add_argument("--dataset", type=O.dataset_spec, default="scand",
                   help="dataset spec name or YAML file (its fps is the folder's frame rate)")
    p.add_argument("--window", type=float, default=1.0, help="window length, seconds")
    p.add_argument("--world-seed", type=int, default=0, help="with --sim: the world")
    p.add_argument("--num-traj", type=O.at_least(1), default=256, help="with --sim: trajectories")
    p.add_argument("--traj-len", type=O.at_least(1), default=128, help="with --sim: frames per trajectory")
    p.set_defaults(func=run)


def run(args) -> int:
    from mwmjax.data.motion import motion_stats

    if args.sim is not None:
        from mwmjax.sim.synth import SynthConfig, simulate_poses
        from mwmjax.sim.world import make_world

        cfg = SynthConfig()
        poses, _ = simulate_poses(make_world(args.world_seed), args.sim, args.num_traj, args.traj_len, cfg)
        stats = motion_stats(list(poses), cfg.rate_hz, args.window)
        stats["source"] = f"built-in operator: world {args.world_seed}, trajectory seed {args.sim}"
    else:
        from mwmjax.data.nwm_format import NWMFolderDataset

        ds = NWMFolderDataset(args.root, args.split, args.dataset, on_bad="skip")
        stats = motion_stats((ds.poses(i) for i in range(ds.num_trajectories)), ds.spec.fps, args.window)
        stats["source"] = str(ds.root)
    print(json.dumps(stats, indent=1))
    return 0
