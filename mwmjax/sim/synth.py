"""Synthetic teleoperation-like recordings from the built-in world (`mwmjax.sim`).

A scripted "operator" drives the robot towards random goals along grid shortest paths (pure
pursuit with a turn-rate limit and noise), and now and then pauses, turns in place or backs up
a little; after a collision it backs off and re-plans. Every move is executed by
`mwmjax.sim.robot.step`, so the stored poses are physical. Frames are rendered at each pose.

Outputs (all deterministic for a seed):

- `synth_arrays(...)`: in-memory frames (N, H, W, 3) uint8 and poses (N, 3) per trajectory.
- `write_dataset(...)`: the NWM format, `<out>/<traj>/<i>.jpg`, `<out>/<traj>/traj_data.pkl`
  ({"position": (N, 2) float64, "yaw": (N,) float64}), `<out>/{train,test}/traj_names.txt`,
  and `<out>/synth_meta.json` (world seed and configs, so the world can be rebuilt for
  closed-loop evaluation).
- `write_bags(...)`: one ROS 2 bag folder per trajectory (`<dir>/<traj>/<traj>.mcap` +
  `metadata.yaml`): JPEG sensor_msgs/msg/CompressedImage on /camera/rgb/image_raw/compressed at
  the frame rate and nav_msgs/msg/Odometry on /odom at a higher rate, header stamps = log times.
  The JPEG bytes are the ones in the NWM folder, and odometry samples fall on the frame stamps.

CLI: `mwm data synth --out DIR [--seed 0] [--num-traj 32] [--traj-len 64] [--image-size 64] [--mcap DIR]`.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import pickle
import shutil
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from mwmjax.errors import MWMError

CAMERA_TOPIC = "/camera/rgb/image_raw/compressed"
ODOM_TOPIC = "/odom"
META_FILE = "synth_meta.json"
BAG_START_NS = 1_700_000_000 * 10**9  # first bag's start; bag i starts i hours later


@dataclass(frozen=True)
class SynthConfig:
    """How the simulated operator drives and how the recording is written."""

    rate_hz: float = 4.0  # frame rate
    speed: float = 1.0  # m/s cruise speed (0.25 m per frame at 4 Hz)
    max_turn_rate: float = 1.6  # rad/s
    speed_noise: float = 0.1  # relative, per frame
    yaw_noise: float = 0.04  # rad per frame
    lateral_noise: float = 0.005  # m per frame
    min_goal_distance: float = 4.0  # m (grid geodesic)
    p_pause: float = 0.015  # per driving frame
    pause_frames: tuple = (2, 8)
    p_turn: float = 0.01
    p_reverse: float = 0.01
    reverse_frames: tuple = (2, 4)
    reverse_speed: float = 0.5  # fraction of cruise speed
    fov_deg: float = 90.0
    jpeg_quality: int = 95
    test_fraction: float = 0.2
    odom_hz: float = 20.0

    def __post_init__(self):
        if not self.rate_hz > 0 or not self.odom_hz >= self.rate_hz:
            raise MWMError(f"SynthConfig: need rate_hz > 0 and odom_hz >= rate_hz, got {self.rate_hz}, {self.odom_hz}")
        if not 0.0 <= self.test_fraction < 1.0:
            raise MWMError(f"SynthConfig.test_fraction={self.test_fraction} must be in [0, 1)")
        if not 1 <= self.jpeg_quality <= 100:
            raise MWMError(f"SynthConfig.jpeg_quality={self.jpeg_quality} must be in 1..100")


# ---------------------------------------------------------------------------- the operator
class _Operator:
    """One trajectory's scripted driver. `act(pose, collided)` -> action (dx, dy, dyaw) for the next frame."""

    def __init__(self, world, rng: np.random.Generator, cfg: SynthConfig):
        from mwmjax.sim.robot import RobotConfig

        self.world, self.rng, self.cfg = world, rng, cfg
        self.wall = np.asarray(world.wall)
        self.radius = RobotConfig().radius
        self.dt = 1.0 / cfg.rate_hz
        self.mode, self.left, self.turn_left = "go", 0, 0.0
        self.path = None
        self.wp = 0

    def start_pose(self) -> np.ndarray:
        free = np.argwhere(~self.wall)
        iy, ix = free[self.rng.integers(len(free))]
        off = self.rng.uniform(self.radius, 1.0 - self.radius, 2)
        return np.array([ix + off[0], iy + off[1], self.rng.uniform(-np.pi, np.pi)], np.float32)

    def _new_goal(self, pose):
        from mwmjax.sim.robot import bfs_distances, cell_of, shortest_path

        here = cell_of(pose)
        dist = bfs_distances(self.world, here)
        far = np.argwhere(np.isfinite(dist) & (dist >= self.cfg.min_goal_distance))
        if len(far) == 0:
            far = np.argwhere(np.isfinite(dist) & (dist > 0))
        if len(far) == 0:  # a one-cell world: wander in place
            self.path = np.array([[here[0] + 0.5, here[1] + 0.5]])
        else:
            gy, gx = far[self.rng.integers(len(far))]
            self.path = shortest_path(self.world, pose[:2], (gx + 0.5, gy + 0.5))
        self.wp = 1 if len(self.path) > 1 else 0

    def _drive(self, pose) -> np.ndarray:
        cfg = self.cfg
        if self.path is None:
            self._new_goal(pose)
        xy = pose[:2].astype(np.float64)
        # Advance along the waypoints; 0.35 m keeps the cut corner clear of the robot's radius.
        while self.wp < len(self.path) - 1 and np.hypot(*(self.path[self.wp] - xy)) < 0.35:
            self.wp += 1
        target = self.path[self.wp]
        if self.wp == len(self.path) - 1 and np.hypot(*(target - xy)) < 0.3:
            self._new_goal(pose)
            target = self.path[self.wp]
        err = math.remainder(math.atan2(target[1] - xy[1], target[0] - xy[0]) - float(pose[2]), 2 * math.pi)
        max_turn = cfg.max_turn_rate * self.dt
        dyaw = float(np.clip(err, -max_turn, max_turn)) + cfg.yaw_noise * self.rng.standard_normal()
        v = cfg.speed * max(0.0, 1.0 + cfg.speed_noise * self.rng.standard_normal()) * max(0.0, math.cos(err))
        s = v * self.dt
        # A unicycle's chord: translation along the mean heading of the step.
        return np.array([s * math.cos(dyaw / 2), s * math.sin(dyaw / 2) + cfg.lateral_noise * self.rng.standard_normal(), dyaw])

    def act(self, pose: np.ndarray, collided: bool) -> np.ndarray:
        cfg, rng = self.cfg, self.rng
        if collided and self.mode in ("go", "reverse"):
            # Back off from the wall, then re-plan from wherever we end up.
            self.mode, self.left, self.path = ("reverse", 2, None) if self.mode == "go" else ("go", 0, None)
        if self.mode == "go":
            r = rng.random()
            if r < cfg.p_pause:
                self.mode, self.left = "pause", int(rng.integers(cfg.pause_frames[0], cfg.pause_frames[1] + 1))
            elif r < cfg.p_pause + cfg.p_turn:
                self.mode = "turn"
                self.turn_left = float(rng.choice([-1.0, 1.0]) * rng.uniform(np.pi / 2, np.pi))
            elif r < cfg.p_pause + cfg.p_turn + cfg.p_reverse:
                self.mode, self.left = "reverse", int(rng.integers(cfg.reverse_frames[0], cfg.reverse_frames[1] + 1))
        if self.mode == "pause":
            self.left -= 1
            if self.left <= 0:
                self.mode = "go"
            return np.zeros(3)
        if self.mode == "turn":
            max_turn = cfg.max_turn_rate * self.dt
            d = float(np.clip(self.turn_left, -max_turn, max_turn))
            self.turn_left -= d
            if abs(self.turn_left) < 1e-6:
                self.mode = "go"
            return np.array([0.0, 0.0, d])
        if self.mode == "reverse":
            self.left -= 1
            if self.left <= 0:
                self.mode, self.path = "go", None
            s = -cfg.reverse_speed * cfg.speed * self.dt
            return np.array([s, 0.0, cfg.yaw_noise * rng.standard_normal()])
        return self._drive(pose)


def simulate_poses(world, seed: int, n_traj: int, traj_len: int, cfg: SynthConfig = SynthConfig()):
    """Drive n_traj operators for traj_len frames in `world`.

    Returns poses (n_traj, traj_len, 3) float32 (yaw in [−π, π)) and collided (n_traj, traj_len − 1) bool.
    Trajectory i depends only on (seed, i), not on n_traj.
    """
    import jax.numpy as jnp

    from mwmjax.sim.robot import step_batch

    if n_traj < 1 or traj_len < 1:
        raise MWMError(f"need at least one trajectory of one frame, got num_traj={n_traj}, traj_len={traj_len}")
    ops = [_Operator(world, np.random.default_rng(np.random.SeedSequence([int(seed), 1, i])), cfg) for i in range(n_traj)]
    poses = np.zeros((n_traj, traj_len, 3), np.float32)
    collided = np.zeros((n_traj, max(traj_len - 1, 0)), bool)
    poses[:, 0] = [op.start_pose() for op in ops]
    hit = np.zeros(n_traj, bool)
    batch = max(8, 1 << (n_traj - 1).bit_length())  # padded to a power of two: few compilations
    for t in range(traj_len - 1):
        acts = np.zeros((batch, 3), np.float32)
        acts[:n_traj] = [op.act(poses[i, t], bool(hit[i])) for i, op in enumerate(ops)]
        cur = np.concatenate([poses[:, t], np.repeat(poses[:1, t], batch - n_traj, 0)])
        nxt, hit = step_batch(world, jnp.asarray(cur), jnp.asarray(acts))
        poses[:, t + 1] = np.asarray(nxt)[:n_traj]
        hit = np.asarray(hit)[:n_traj]
        collided[:, t] = hit
    return poses, collided


def render_poses(world, poses: np.ndarray, image_size: int, fov_deg: float, chunk: int = 128) -> np.ndarray:
    """poses (..., 3) -> frames (..., S, S, 3) uint8, rendered in padded chunks of a fixed size
    (one compilation per image size, whatever the number of poses)."""
    import jax.numpy as jnp

    from mwmjax.sim.render import render

    flat = np.asarray(poses, np.float32).reshape(-1, 3)
    n = len(flat)
    out = np.zeros((n, image_size, image_size, 3), np.uint8)
    for a in range(0, n, chunk):
        part = flat[a : a + chunk]
        k = len(part)
        if k < chunk:
            part = np.concatenate([part, np.repeat(part[-1:], chunk - k, 0)])
        imgs = np.asarray(render(world, jnp.asarray(part), image_size, image_size, math.radians(fov_deg)))
        out[a : a + k] = imgs[:k]
    return out.reshape(*np.shape(poses)[:-1], image_size, image_size, 3)


def synth_arrays(
    seed: int,
    n_traj: int,
    traj_len: int,
    image_size: int = 64,
    world_config=None,
    cfg: SynthConfig = SynthConfig(),
    world_seed: int | None = None,
):
    """In-memory synthetic trajectories: (frames list of (N, S, S, 3) uint8, poses list of (N, 3) float64).

    The world is `make_world(world_seed or seed, world_config)`.
    """
    from mwmjax.sim.world import WorldConfig, make_world

    world = make_world(seed if world_seed is None else world_seed, world_config or WorldConfig())
    poses, _ = simulate_poses(world, seed, n_traj, traj_len, cfg)
    frames = render_poses(world, poses, image_size, cfg.fov_deg)
    return [f for f in frames], [p.astype(np.float64) for p in poses]


# ---------------------------------------------------------------------------- writers
def traj_names(seed: int, n_traj: int) -> list[str]:
    return [f"synth_s{seed}_{i:04d}" for i in range(n_traj)]


def split_names(names: list[str], seed: int, test_fraction: float) -> tuple[list[str], list[str]]:
    """Seeded train/test split; at least one test trajectory when there are two or more and test_fraction > 0."""
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), 2]))
    order = rng.permutation(len(names))
    n_test = int(round(test_fraction * len(names)))
    if test_fraction > 0 and len(names) >= 2:
        n_test = min(max(n_test, 1), len(names) - 1)
    test = sorted(names[i] for i in order[:n_test])
    train = sorted(names[i] for i in order[n_test:])
    return train, test


def encode_jpeg(rgb: np.ndarray, quality: int) -> bytes:
    import cv2

    ok, buf = cv2.imencode(".jpg", np.ascontiguousarray(rgb[..., ::-1]), [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    if not ok:
        raise MWMError("OpenCV could not encode a JPEG frame; check the opencv-python-headless install")
    return buf.tobytes()


class _AtomicDir:
    """Build a folder under a temporary name next to `dest`, then rename it into place.

    If `dest` exists it must be empty unless overwrite=True; the old folder is removed only
    after the new one is in place, so a failure never loses what was there."""

    def __init__(self, dest: Path, overwrite: bool):
        self.dest = Path(dest)
        if self.dest.exists() and not self.dest.is_dir():
            raise MWMError(f"{self.dest} exists and is not a folder; choose another output path")
        if self.dest.exists() and any(self.dest.iterdir()) and not overwrite:
            raise MWMError(f"{self.dest} already exists and is not empty; remove it or pass --overwrite")
        self.tmp = self.dest.parent / f".{self.dest.name}.tmp-{os.getpid()}"

    def __enter__(self) -> Path:
        self.dest.parent.mkdir(parents=True, exist_ok=True)
        if self.tmp.exists():
            shutil.rmtree(self.tmp)
        self.tmp.mkdir()
        return self.tmp

    def __exit__(self, exc_type, exc, tb):
        if exc_type is not None:
            shutil.rmtree(self.tmp, ignore_errors=True)
            return False
        old = None
        if self.dest.exists():
            old = self.dest.parent / f".{self.dest.name}.old-{os.getpid()}"
            os.replace(self.dest, old)
        os.replace(self.tmp, self.dest)
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)
        return False


def write_dataset(out, names, frames_jpeg, poses, train, test, meta: dict, overwrite: bool = False) -> Path:
    """The NWM folder layout. frames_jpeg[i]: list of JPEG bytes; poses[i]: (N, 3)."""
    with _AtomicDir(Path(out), overwrite) as tmp:
        for name, jpegs, pose in zip(names, frames_jpeg, poses):
            d = tmp / name
            d.mkdir()
            for i, data in enumerate(jpegs):
                (d / f"{i}.jpg").write_bytes(data)  # inside the temp folder; its rename is the atomic step
            pose = np.asarray(pose, np.float64)
            with open(d / "traj_data.pkl", "wb") as f:
                pickle.dump({"position": pose[:, :2].copy(), "yaw": pose[:, 2].copy()}, f)
        for split, lst in (("train", train), ("test", test)):
            (tmp / split).mkdir()
            (tmp / split / "traj_names.txt").write_text("".join(n + "\n" for n in lst))
        (tmp / META_FILE).write_text(json.dumps(meta, indent=1, sort_keys=True) + "\n")
    return Path(out)


# ROS 2 message definitions as rosbag2 stores them (dependencies appended after '=' separators).
_SEP = "=" * 80 + "\n"
_HEADER = "MSG: std_msgs/Header\nbuiltin_interfaces/Time stamp\nstring frame_id\n"
_TIME = "MSG: builtin_interfaces/Time\nint32 sec\nuint32 nanosec\n"
COMPRESSED_IMAGE_MSGDEF = "std_msgs/Header header\nstring format\nuint8[] data\n" + _SEP + _HEADER + _SEP + _TIME
ODOMETRY_MSGDEF = (
    "std_msgs/Header header\nstring child_frame_id\ngeometry_msgs/PoseWithCovariance pose\n"
    "geometry_msgs/TwistWithCovariance twist\n"
    + _SEP + _HEADER + _SEP + _TIME
    + _SEP + "MSG: geometry_msgs/PoseWithCovariance\ngeometry_msgs/Pose pose\nfloat64[36] covariance\n"
    + _SEP + "MSG: geometry_msgs/Pose\ngeometry_msgs/Point position\ngeometry_msgs/Quaternion orientation\n"
    + _SEP + "MSG: geometry_msgs/Point\nfloat64 x\nfloat64 y\nfloat64 z\n"
    + _SEP + "MSG: geometry_msgs/Quaternion\nfloat64 x\nfloat64 y\nfloat64 z\nfloat64 w\n"
    + _SEP + "MSG: geometry_msgs/TwistWithCovariance\ngeometry_msgs/Twist twist\nfloat64[36] covariance\n"
    + _SEP + "MSG: geometry_msgs/Twist\ngeometry_msgs/Vector3 linear\ngeometry_msgs/Vector3 angular\n"
    + _SEP + "MSG: geometry_msgs/Vector3\nfloat64 x\nfloat64 y\nfloat64 z\n"
)


def _stamp(ns: int) -> dict:
    return {"sec": ns // 10**9, "nanosec": ns % 10**9}


def odometry_samples(poses: np.ndarray, rate_hz: float, odom_hz: float, start_ns: int):
    """Odometry at odom_hz interpolated between the frame poses (N, 3): linear in xy, shortest arc in yaw.

    Returns (stamps_ns (M,) int64, poses (M, 3) with yaw in [−π, π), body-frame twist (M, 3) = (vx, vy, wz)).
    When odom_hz is a multiple of rate_hz, every frame time has a sample equal to that frame's pose."""
    poses = np.asarray(poses, np.float64)
    n = len(poses)
    ratio = odom_hz / rate_hz
    m = int(math.floor((n - 1) * ratio + 1e-9)) + 1
    j = np.arange(m)
    t = j / ratio  # in frame units; exact integers at frame times when ratio is an integer
    stamps = start_ns + np.round(j * 1e9 / odom_hz).astype(np.int64)
    k = np.minimum(np.floor(t).astype(np.int64), n - 1)
    k1 = np.minimum(k + 1, n - 1)
    a = t - k
    d = poses[k1] - poses[k]
    dyaw = np.remainder(d[:, 2] + np.pi, 2 * np.pi) - np.pi
    on_frame = a == 0.0
    xy = np.where(on_frame[:, None], poses[k, :2], poses[k, :2] + a[:, None] * d[:, :2])
    yaw = np.where(on_frame, poses[k, 2], np.remainder(poses[k, 2] + a * dyaw + np.pi, 2 * np.pi) - np.pi)
    vel = d[:, :2] * rate_hz
    c, s = np.cos(yaw), np.sin(yaw)
    twist = np.stack([c * vel[:, 0] + s * vel[:, 1], -s * vel[:, 0] + c * vel[:, 1], dyaw * rate_hz], -1)
    return stamps, np.concatenate([xy, yaw[:, None]], -1), twist


def _bag_metadata(name: str, file_name: str, start_ns: int, end_ns: int, counts: dict) -> dict:
    topics = [
        {
            "message_count": counts[topic],
            "topic_metadata": {
                "name": topic,
                "offered_qos_profiles": "",
                "serialization_format": "cdr",
                "type": msgtype,
                "type_description_hash": "",
            },
        }
        for topic, msgtype in ((CAMERA_TOPIC, "sensor_msgs/msg/CompressedImage"), (ODOM_TOPIC, "nav_msgs/msg/Odometry"))
    ]
    total = sum(counts.values())
    return {
        "rosbag2_bagfile_information": {
            "version": 9,
            "storage_identifier": "mcap",
            "duration": {"nanoseconds": int(end_ns - start_ns)},
            "starting_time": {"nanoseconds_since_epoch": int(start_ns)},
            "message_count": total,
            "topics_with_message_count": topics,
            "compression_format": "",
            "compression_mode": "",
            "relative_file_paths": [file_name],
            "files": [
                {
                    "path": file_name,
                    "starting_time": {"nanoseconds_since_epoch": int(start_ns)},
                    "duration": {"nanoseconds": int(end_ns - start_ns)},
                    "message_count": total,
                }
            ],
            "custom_data": {"generator": "mwmjax data_tools.synth", "trajectory": name},
            "ros_distro": "mwmjax-synth",
        }
    }


def write_bag(folder: Path, name: str, jpegs: list[bytes], poses: np.ndarray, cfg: SynthConfig, start_ns: int) -> None:
    """One ROS 2 bag folder (MCAP storage): `<folder>/<name>.mcap` + `metadata.yaml`."""
    import yaml
    from mcap_ros2.writer import Writer

    folder.mkdir(parents=True)
    file_name = f"{name}.mcap"
    n = len(jpegs)
    frame_ns = start_ns + np.round(np.arange(n) * 1e9 / cfg.rate_hz).astype(np.int64)
    o_ns, o_pose, o_twist = odometry_samples(poses, cfg.rate_hz, cfg.odom_hz, start_ns)
    zeros36 = [0.0] * 36
    with open(folder / file_name, "wb") as f:
        w = Writer(f)
        img_schema = w.register_msgdef("sensor_msgs/msg/CompressedImage", COMPRESSED_IMAGE_MSGDEF)
        odom_schema = w.register_msgdef("nav_msgs/msg/Odometry", ODOMETRY_MSGDEF)
        events = [(int(t), 0, i) for i, t in enumerate(frame_ns)] + [(int(t), 1, j) for j, t in enumerate(o_ns)]
        seq = {0: 0, 1: 0}
        for t, kind, i in sorted(events, key=lambda e: (e[0], e[1])):
            if kind == 0:
                msg = {"header": {"stamp": _stamp(t), "frame_id": "camera_rgb_optical_frame"}, "format": "jpeg", "data": jpegs[i]}
                w.write_message(CAMERA_TOPIC, img_schema, msg, log_time=t, publish_time=t, sequence=seq[0])
            else:
                x, y, yaw = (float(v) for v in o_pose[i])
                vx, vy, wz = (float(v) for v in o_twist[i])
                msg = {
                    "header": {"stamp": _stamp(t), "frame_id": "odom"},
                    "child_frame_id": "base_link",
                    "pose": {
                        "pose": {
                            "position": {"x": x, "y": y, "z": 0.0},
                            "orientation": {"x": 0.0, "y": 0.0, "z": math.sin(yaw / 2), "w": math.cos(yaw / 2)},
                        },
                        "covariance": zeros36,
                    },
                    "twist": {
                        "twist": {"linear": {"x": vx, "y": vy, "z": 0.0}, "angular": {"x": 0.0, "y": 0.0, "z": wz}},
                        "covariance": zeros36,
                    },
                }
                w.write_message(ODOM_TOPIC, odom_schema, msg, log_time=t, publish_time=t, sequence=seq[1])
            seq[kind] += 1
        w.finish()
    end_ns = int(max(frame_ns[-1], o_ns[-1]))
    meta = _bag_metadata(name, file_name, start_ns, end_ns, {CAMERA_TOPIC: n, ODOM_TOPIC: len(o_ns)})
    (folder / "metadata.yaml").write_text(yaml.safe_dump(meta, sort_keys=False))


def write_bags(out, names, frames_jpeg, poses, cfg: SynthConfig, overwrite: bool = False) -> Path:
    """One ROS 2 MCAP bag folder per trajectory under `out` (written atomically as a whole)."""
    with _AtomicDir(Path(out), overwrite) as tmp:
        for i, (name, jpegs, pose) in enumerate(zip(names, frames_jpeg, poses)):
            write_bag(tmp / name, name, jpegs, pose, cfg, BAG_START_NS + i * 3600 * 10**9)
    return Path(out)


def synthesize(
    out,
    seed: int = 0,
    num_traj: int = 32,
    traj_len: int = 64,
    image_size: int = 64,
    mcap=None,
    world_config=None,
    cfg: SynthConfig = SynthConfig(),
    overwrite: bool = False,
) -> dict:
    """Simulate, render and write the NWM dataset (and bags if `mcap`). Returns the metadata written."""
    from mwmjax.sim.world import WorldConfig, make_world, world_summary

    if image_size < 8:
        raise MWMError(f"--image-size {image_size} is too small; use at least 8 pixels")
    wcfg = world_config or WorldConfig()
    world = make_world(seed, wcfg)
    poses, collided = simulate_poses(world, seed, num_traj, traj_len, cfg)
    frames = render_poses(world, poses, image_size, cfg.fov_deg)
    jpegs = [[encode_jpeg(f, cfg.jpeg_quality) for f in traj] for traj in frames]
    names = traj_names(seed, num_traj)
    train, test = split_names(names, seed, cfg.test_fraction)
    meta = {
        "generator": "data_tools.synth",
        "seed": int(seed),
        "world_seed": int(seed),
        "world": world_summary(world),
        "synth_config": dataclasses.asdict(cfg),
        "image_size": int(image_size),
        "fov_deg": float(cfg.fov_deg),
        "rate_hz": float(cfg.rate_hz),
        "num_traj": int(num_traj),
        "traj_len": int(traj_len),
        "collisions": int(collided.sum()),
        "train": train,
        "test": test,
    }
    if mcap is not None:
        write_bags(mcap, names, jpegs, poses, cfg, overwrite)
        meta["mcap"] = str(mcap)
    write_dataset(out, names, jpegs, poses, train, test, meta, overwrite)
    return meta


def load_world(dataset_root):
    """Rebuild the world a synthetic dataset was recorded in (from its synth_meta.json)."""
    from mwmjax.sim.world import WorldConfig, make_world

    path = Path(dataset_root) / META_FILE
    if not path.exists():
        raise MWMError(f"{path} not found: {dataset_root} is not a dataset written by `mwm data synth`")
    meta = json.loads(path.read_text())
    c = dict(meta["world"]["config"])
    c["ceiling_rgb"] = tuple(c["ceiling_rgb"])
    return make_world(meta["world_seed"], WorldConfig(**c)), meta


# ---------------------------------------------------------------------------- CLI
def register(data_subparsers):
    p = data_subparsers.add_parser(
        "synth",
        help="record synthetic teleoperation trajectories in the built-in world (NWM folder + optional ROS 2 bags)",
        description="Drive a scripted operator through a procedural indoor world and write the frames and poses "
        "in NWM's format (and, with --mcap, as ROS 2 MCAP bags, one per trajectory).",
    )
    p.add_argument("--out", required=True, help="dataset folder to create (NWM format)")
    p.add_argument("--seed", type=int, default=0, help="world and trajectory seed (default 0)")
    p.add_argument("--num-traj", type=int, default=32, help="number of trajectories (default 32)")
    p.add_argument("--traj-len", type=int, default=64, help="frames per trajectory at 4 Hz (default 64)")
    p.add_argument("--image-size", type=int, default=64, help="square frame side in pixels (default 64)")
    p.add_argument("--mcap", default=None, help="also write ROS 2 MCAP bags, one folder per trajectory, under this folder")
    p.add_argument("--world-size", type=int, default=20, help="grid cells per side of the world (default 20)")
    p.add_argument("--fov-deg", type=float, default=90.0, help="horizontal field of view in degrees (default 90)")
    p.add_argument("--overwrite", action="store_true", help="replace existing output folders")
    p.set_defaults(func=run)


def run(args) -> int:
    from mwmjax.sim.world import WorldConfig

    meta = synthesize(
        args.out,
        seed=args.seed,
        num_traj=args.num_traj,
        traj_len=args.traj_len,
        image_size=args.image_size,
        mcap=args.mcap,
        world_config=WorldConfig(size=args.world_size),
        cfg=SynthConfig(fov_deg=args.fov_deg),
        overwrite=args.overwrite,
    )
    print(
        f"wrote {meta['num_traj']} trajectories x {meta['traj_len']} frames ({meta['image_size']}px) to {args.out}"
        f" (train {len(meta['train'])}, test {len(meta['test'])}, {meta['collisions']} collision steps)"
        + (f"; bags under {args.mcap}" if args.mcap else "")
    )
    return 0
