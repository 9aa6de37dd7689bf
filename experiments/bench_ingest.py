"""Throughput of `mwm data ingest` on a synthetic robot log.

Writes a large log (640x480 JPEG CompressedImage at 15 Hz + Odometry at 50 Hz, a few pre-encoded
JPEGs repeated so generation is quick; the robot drives forward with a stop every minute), then
times ingest into a fresh folder and prints a Markdown table of MB of bag per second.

    python experiments/bench_ingest.py                       # 1 GB MCAP, keep JPEGs, 2 threads
    python experiments/bench_ingest.py --size-mb 300 --formats mcap ros1 --resize 320 240
"""

from __future__ import annotations

import argparse
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from data_tools.ingest import IngestConfig, ingest_bag  # noqa: E402

CAM_HZ, ODOM_HZ, T0_NS = 15.0, 50.0, 1_700_000_000 * 10**9


def _jpegs(n=6, seed=0):
    """n distinct 640x480 JPEGs (gradients + blurred texture, ~65 kB each at quality 90, the size
    of a typical robot camera frame)."""
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:480, 0:640]
    out = []
    for k in range(n):
        base = np.stack([(xx + 40 * k) % 256, (yy + 30 * k) % 256, (xx + yy) % 256], -1).astype(np.float32)
        img = np.clip(base + rng.normal(0, 12, base.shape), 0, 255).astype(np.uint8)
        img = cv2.GaussianBlur(img, (3, 3), 0)
        out.append(cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 90])[1].tobytes())
    return out


def _pose(t):
    """Forward at 1 m/s with a gentle weave, stopping for 5 s every 60 s. → x, y, yaw."""
    moving = (t % 60.0) < 55.0
    s = np.where(moving, t - 5.0 * (t // 60.0), 55.0 + 55.0 * (t // 60.0))
    yaw = 0.3 * np.sin(0.05 * s)
    return s, 0.5 * np.sin(0.02 * s), yaw  # approximate path; only the pose stream matters here


def _events(size_bytes, jpeg_len):
    seconds = size_bytes / (CAM_HZ * jpeg_len)
    n_img, n_odom = int(seconds * CAM_HZ), int(seconds * ODOM_HZ) + 1
    ev = [(int(k * 1e9 / CAM_HZ) + 3_000_000, 0, k) for k in range(n_img)]
    ev += [(int(k * 1e9 / ODOM_HZ), 1, k) for k in range(n_odom)]
    ev.sort()
    return ev, n_img, n_odom


def write_mcap(path: Path, size_bytes: int, jpegs) -> tuple[int, int]:
    from mcap.writer import CompressionType
    from mcap_ros2.writer import Writer
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS2_HUMBLE)
    ev, n_img, n_odom = _events(size_bytes, np.mean([len(j) for j in jpegs]))
    with open(path, "wb") as f:
        w = Writer(f, compression=CompressionType.NONE, chunk_size=4 << 20)
        isch = w.register_msgdef("sensor_msgs/msg/CompressedImage",
                                 ts.generate_msgdef("sensor_msgs/msg/CompressedImage", ros_version=2)[0])
        osch = w.register_msgdef("nav_msgs/msg/Odometry",
                                 ts.generate_msgdef("nav_msgs/msg/Odometry", ros_version=2)[0])
        zero3 = {"x": 0.0, "y": 0.0, "z": 0.0}
        for ns, kind, k in ev:
            t = T0_NS + ns
            hdr = {"stamp": {"sec": t // 10**9, "nanosec": t % 10**9}, "frame_id": "base"}
            if kind == 0:
                w.write_message("/camera/rgb/image_raw/compressed", isch,
                                {"header": hdr, "format": "jpeg", "data": jpegs[k % len(jpegs)]}, log_time=t)
            else:
                x, y, yaw = _pose(ns / 1e9)
                pose = {"position": {"x": float(x), "y": float(y), "z": 0.0},
                        "orientation": {"x": 0.0, "y": 0.0, "z": float(np.sin(yaw / 2)), "w": float(np.cos(yaw / 2))}}
                w.write_message("/odom", osch, {
                    "header": hdr, "child_frame_id": "base_link",
                    "pose": {"pose": pose, "covariance": [0.0] * 36},
                    "twist": {"twist": {"linear": zero3, "angular": zero3}, "covariance": [0.0] * 36}},
                    log_time=t)
        w.finish()
    return n_img, n_odom


def write_ros1(path: Path, size_bytes: int, jpegs) -> tuple[int, int]:
    from rosbags.rosbag1 import Writer
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS1_NOETIC)
    M = ts.types
    ev, n_img, n_odom = _events(size_bytes, np.mean([len(j) for j in jpegs]))
    Time, Header = M["builtin_interfaces/msg/Time"], M["std_msgs/msg/Header"]
    Vec, Quat, Point = M["geometry_msgs/msg/Vector3"], M["geometry_msgs/msg/Quaternion"], M["geometry_msgs/msg/Point"]
    Pose, PWC = M["geometry_msgs/msg/Pose"], M["geometry_msgs/msg/PoseWithCovariance"]
    Twist, TWC = M["geometry_msgs/msg/Twist"], M["geometry_msgs/msg/TwistWithCovariance"]
    Odom, CImg = M["nav_msgs/msg/Odometry"], M["sensor_msgs/msg/CompressedImage"]
    cov = np.zeros(36)
    arrays = [np.frombuffer(j, np.uint8) for j in jpegs]
    with Writer(path) as w:
        ci = w.add_connection("/image_raw/compressed", "sensor_msgs/msg/CompressedImage", typestore=ts)
        co = w.add_connection("/jackal_velocity_controller/odom", "nav_msgs/msg/Odometry", typestore=ts)
        for seq, (ns, kind, k) in enumerate(ev):
            t = T0_NS + ns
            hdr = Header(seq=seq, stamp=Time(sec=t // 10**9, nanosec=t % 10**9), frame_id="base")
            if kind == 0:
                msg = CImg(header=hdr, format="jpeg", data=arrays[k % len(arrays)])
                w.write(ci, t, ts.serialize_ros1(msg, "sensor_msgs/msg/CompressedImage"))
            else:
                x, y, yaw = _pose(ns / 1e9)
                msg = Odom(header=hdr, child_frame_id="base_link",
                           pose=PWC(pose=Pose(position=Point(x=float(x), y=float(y), z=0.0),
                                              orientation=Quat(x=0.0, y=0.0, z=float(np.sin(yaw / 2)),
                                                               w=float(np.cos(yaw / 2)))), covariance=cov),
                           twist=TWC(twist=Twist(linear=Vec(x=0.0, y=0.0, z=0.0), angular=Vec(x=0.0, y=0.0, z=0.0)),
                                     covariance=cov))
                w.write(co, t, ts.serialize_ros1(msg, "nav_msgs/msg/Odometry"))
    return n_img, n_odom


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--size-mb", type=float, default=1024.0, help="bag size in MB (default 1024)")
    ap.add_argument("--formats", nargs="+", default=["mcap"], choices=["mcap", "ros1"])
    ap.add_argument("--resize", type=int, nargs=2, metavar=("W", "H"),
                    help="also time a run that resizes frames to W x H")
    ap.add_argument("--workers", type=int, default=2, help="image threads (default 2)")
    ap.add_argument("--tmp", default=None, help="folder for the bag and the output")
    args = ap.parse_args(argv)

    jpegs = _jpegs()
    root = Path(tempfile.mkdtemp(prefix="bench_ingest_", dir=args.tmp))
    rows = []
    try:
        for fmt in args.formats:
            bag = root / ("bench.mcap" if fmt == "mcap" else "bench.bag")
            t = time.perf_counter()
            n_img, n_odom = (write_mcap if fmt == "mcap" else write_ros1)(bag, int(args.size_mb * 1e6), jpegs)
            gen = time.perf_counter() - t
            mb = bag.stat().st_size / 1e6
            print(f"wrote {bag.name}: {mb:.0f} MB, {n_img} images, {n_odom} odometry in {gen:.1f} s", flush=True)
            for size in [None] + ([tuple(args.resize)] if args.resize else []):
                out = root / "out"
                shutil.rmtree(out, ignore_errors=True)
                t = time.perf_counter()
                s = ingest_bag(bag, IngestConfig(out=str(out), image_size=size, workers=args.workers))
                dt = time.perf_counter() - t
                rows.append((fmt, mb, n_img, s["frames_written"], len(s["trajectories"]),
                             "keep" if size is None else f"{size[0]}x{size[1]}", args.workers, dt, mb / dt))
                print(f"  ingest ({rows[-1][5]}): {dt:.2f} s", flush=True)
            bag.unlink()
    finally:
        shutil.rmtree(root, ignore_errors=True)
    cpus = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    print(f"\nMachine: {cpus} CPUs available to this process.\n")
    print("| format | bag MB | images | frames written | trajectories | frames | threads | seconds | MB/s |")
    print("|---|---:|---:|---:|---:|---|---:|---:|---:|")
    for r in rows:
        print(f"| {r[0]} | {r[1]:.0f} | {r[2]} | {r[3]} | {r[4]} | {r[5]} | {r[6]} | {r[7]:.2f} | {r[8]:.0f} |")


if __name__ == "__main__":
    main()
