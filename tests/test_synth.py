"""Synthetic recordings from the built-in world: arrays, NWM folder, ROS 2 bags, ingest round trip."""

import json
import math
import pickle

import cv2
import jax.numpy as jnp
import numpy as np
import pytest

from data_tools import synth
from mwmjax.errors import MWMError
from mwmjax.sim import synth as sim_synth
from mwmjax.sim.render import render
from mwmjax.sim.robot import is_free
from mwmjax.sim.world import make_world

N_TRAJ, LEN, SIZE, SEED = 4, 24, 32, 5


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    root = tmp_path_factory.mktemp("synth")
    meta = synth.synthesize(root / "ds", seed=SEED, num_traj=N_TRAJ, traj_len=LEN, image_size=SIZE, mcap=root / "bags")
    return root, meta


def _decode(path):
    return cv2.imread(str(path), cv2.IMREAD_COLOR)[..., ::-1]


def _load(ds, name):
    with open(ds / name / "traj_data.pkl", "rb") as f:
        return pickle.load(f)


# ---------------------------------------------------------------------------- in-memory API
def test_synth_arrays_are_deterministic_physical_and_rendered_at_their_poses():
    frames, poses = sim_synth.synth_arrays(1, 3, 16, SIZE)
    frames2, poses2 = sim_synth.synth_arrays(1, 3, 16, SIZE)
    assert len(frames) == len(poses) == 3
    for f, p, f2, p2 in zip(frames, poses, frames2, poses2):
        assert f.shape == (16, SIZE, SIZE, 3) and f.dtype == np.uint8 and p.shape == (16, 3)
        assert f.tobytes() == f2.tobytes() and np.array_equal(p, p2)
    world = make_world(1)
    allp = np.concatenate(poses)
    assert bool(is_free(world, jnp.asarray(allp[:, :2], jnp.float32)).all())
    again = np.asarray(render(world, jnp.asarray(poses[1], jnp.float32), SIZE, SIZE, math.radians(90.0)))
    np.testing.assert_array_equal(again, frames[1])
    # trajectory i depends on (seed, i) only
    _, more = sim_synth.synth_arrays(1, 4, 16, SIZE)
    np.testing.assert_array_equal(more[2], poses[2])


def test_operator_drives_like_a_teleoperator():
    world = make_world(0)
    poses, collided = sim_synth.simulate_poses(world, 0, 8, 64)
    d = np.diff(poses[..., :2], axis=1)
    step = np.hypot(d[..., 0], d[..., 1])
    yaw = poses[..., 2]
    dyaw = np.remainder(np.diff(yaw, axis=1) + np.pi, 2 * np.pi) - np.pi
    forward = d[..., 0] * np.cos(yaw[:, :-1]) + d[..., 1] * np.sin(yaw[:, :-1])
    moving = step > 0.15
    assert moving.mean() > 0.5
    assert 0.2 < np.median(step[moving]) < 0.3  # 0.25 m per frame at cruise speed, 4 Hz
    assert step.max() < 0.4
    assert ((step < 1e-6) & (np.abs(dyaw) < 1e-6)).any()  # pauses
    assert ((step < 1e-6) & (np.abs(dyaw) > 0.3)).any()  # turns in place
    assert (forward < -0.05).any()  # short reverses
    assert collided.mean() < 0.05


# ---------------------------------------------------------------------------- NWM folder
def test_dataset_layout_and_splits(recording):
    root, meta = recording
    ds = root / "ds"
    names = synth.traj_names(SEED, N_TRAJ)
    train = (ds / "train" / "traj_names.txt").read_text().split()
    test = (ds / "test" / "traj_names.txt").read_text().split()
    assert sorted(train + test) == names and not set(train) & set(test) and len(test) >= 1
    assert sorted(p.name for p in ds.iterdir()) == sorted(names + ["train", "test", synth.META_FILE])
    for name in names:
        files = sorted(p.name for p in (ds / name).iterdir())
        assert files == sorted([f"{i}.jpg" for i in range(LEN)] + ["traj_data.pkl"])
        d = _load(ds, name)
        assert set(d) == {"position", "yaw"}
        assert d["position"].shape == (LEN, 2) and d["position"].dtype == np.float64
        assert d["yaw"].shape == (LEN,) and d["yaw"].dtype == np.float64
        assert (d["yaw"] >= -np.pi).all() and (d["yaw"] < np.pi).all()
    m = json.loads((ds / synth.META_FILE).read_text())
    assert m["world_seed"] == SEED and m["train"] == train and m["test"] == test
    assert not list(root.glob(".*tmp*"))  # temp folders renamed away


def test_frames_are_views_of_the_world_at_the_stored_poses(recording):
    root, _ = recording
    world, meta = sim_synth.load_world(root / "ds")
    for name in synth.traj_names(SEED, N_TRAJ)[:2]:
        d = _load(root / "ds", name)
        poses = np.concatenate([d["position"], d["yaw"][:, None]], 1)
        free = is_free(world, jnp.asarray(poses[:, :2], jnp.float32))
        assert bool(free.all())
        want = np.asarray(render(world, jnp.asarray(poses, jnp.float32), SIZE, SIZE, math.radians(meta["fov_deg"])))
        got = np.stack([_decode(root / "ds" / name / f"{i}.jpg") for i in range(LEN)])
        err = np.abs(got.astype(np.int32) - want)
        assert err.mean() < 6.0  # JPEG error only (4:2:0 chroma on sharp 32 px edges)...
        for i in range(LEN):  # ...exactly: the re-rendered view encodes to the stored bytes
            q = meta["synth_config"]["jpeg_quality"]
            assert synth.encode_jpeg(want[i], q) == (root / "ds" / name / f"{i}.jpg").read_bytes()
        # and not some other view: turned poses explain the frames much worse
        turned = poses + np.array([0.0, 0.0, 0.6])
        off = np.asarray(render(world, jnp.asarray(turned, jnp.float32), SIZE, SIZE, math.radians(meta["fov_deg"])))
        assert np.abs(got.astype(np.int32) - off).mean() > 3 * err.mean()


def test_writing_is_deterministic_and_never_clobbers(recording, tmp_path):
    root, _ = recording
    out = tmp_path / "again"
    synth.synthesize(out, seed=SEED, num_traj=N_TRAJ, traj_len=LEN, image_size=SIZE)
    for p in sorted((root / "ds").rglob("*")):
        if p.is_file() and p.name != synth.META_FILE:
            assert (out / p.relative_to(root / "ds")).read_bytes() == p.read_bytes(), p.name
    m1, m2 = (json.loads((d / synth.META_FILE).read_text()) for d in (root / "ds", out))
    assert m1.pop("mcap").endswith("bags") and m1 == m2  # the first run also wrote bags
    keep = tmp_path / "keep"
    keep.mkdir()
    (keep / "precious.txt").write_text("x")
    with pytest.raises(MWMError, match="--overwrite"):
        synth.synthesize(keep, seed=0, num_traj=1, traj_len=2, image_size=SIZE)
    assert (keep / "precious.txt").read_text() == "x"
    synth.synthesize(keep, seed=0, num_traj=1, traj_len=2, image_size=SIZE, overwrite=True)
    assert not (keep / "precious.txt").exists() and (keep / "synth_s0_0000" / "1.jpg").exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["again", "keep"]


def test_failed_write_leaves_nothing_behind(tmp_path, monkeypatch):
    def boom(*a, **k):
        raise RuntimeError("disk full")

    monkeypatch.setattr(synth, "encode_jpeg", boom)
    with pytest.raises(RuntimeError):
        synth.synthesize(tmp_path / "ds", seed=0, num_traj=1, traj_len=2, image_size=SIZE)
    assert list(tmp_path.iterdir()) == []
    monkeypatch.undo()
    (tmp_path / "ds").mkdir()
    real = synth.write_dataset

    def half(out, names, jpegs, poses, *a, **k):  # fail after some files are in the temp folder
        return real(out, names, jpegs[:1] + [None], poses, *a, **k)

    monkeypatch.setattr(synth, "write_dataset", half)
    with pytest.raises(TypeError):
        synth.synthesize(tmp_path / "ds", seed=0, num_traj=2, traj_len=2, image_size=SIZE)
    assert [p.name for p in tmp_path.iterdir()] == ["ds"] and not list((tmp_path / "ds").iterdir())


def test_cli_writes_a_dataset(tmp_path, capsys):
    from mwmjax.cli import main

    rc = main(["data", "synth", "--out", str(tmp_path / "ds"), "--seed", "3", "--num-traj", "2", "--traj-len", "5",
               "--image-size", str(SIZE)])
    assert rc == 0 and "wrote 2 trajectories" in capsys.readouterr().out
    assert _decode(tmp_path / "ds" / "synth_s3_0001" / "4.jpg").shape == (SIZE, SIZE, 3)
    assert main(["data", "synth", "--out", str(tmp_path / "ds"), "--num-traj", "1", "--traj-len", "2"]) == 2


# ---------------------------------------------------------------------------- ROS 2 bags
def test_bags_hold_the_same_frames_and_poses(recording):
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    root, _ = recording
    for i, name in enumerate(synth.traj_names(SEED, N_TRAJ)[:2]):
        bag = root / "bags" / name
        assert sorted(p.name for p in bag.iterdir()) == sorted(["metadata.yaml", f"{name}.mcap"])
        d = _load(root / "ds", name)
        start = synth.BAG_START_NS + i * 3600 * 10**9
        images, odom, odom_ns = [], [], []
        with open(bag / f"{name}.mcap", "rb") as f:
            for schema, channel, message, msg in make_reader(f, decoder_factories=[DecoderFactory()]).iter_decoded_messages():
                stamp = msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec
                assert stamp == message.log_time
                if channel.topic == synth.CAMERA_TOPIC:
                    assert schema.name == "sensor_msgs/msg/CompressedImage" and msg.format == "jpeg"
                    images.append((stamp, bytes(msg.data)))
                else:
                    assert channel.topic == synth.ODOM_TOPIC and schema.name == "nav_msgs/msg/Odometry"
                    q = msg.pose.pose.orientation
                    odom_ns.append(stamp)
                    odom.append((msg.pose.pose.position.x, msg.pose.pose.position.y, 2 * math.atan2(q.z, q.w)))
        assert [s for s, _ in images] == [start + k * 250_000_000 for k in range(LEN)]
        for k, (_, data) in enumerate(images):
            assert data == (root / "ds" / name / f"{k}.jpg").read_bytes()
        assert odom_ns == [start + k * 50_000_000 for k in range((LEN - 1) * 5 + 1)]  # 20 Hz
        on_frames = np.array(odom)[::5]
        np.testing.assert_array_equal(on_frames[:, :2], d["position"])
        np.testing.assert_allclose(np.remainder(on_frames[:, 2] - d["yaw"] + np.pi, 2 * np.pi) - np.pi, 0, atol=1e-12)


def test_bags_open_with_rosbags(recording):
    from rosbags.highlevel import AnyReader

    root, _ = recording
    bag = root / "bags" / synth.traj_names(SEED, N_TRAJ)[0]
    with AnyReader([bag]) as r:
        counts = {c.topic: c.msgcount for c in r.connections}
        msgs = [r.deserialize(raw, c.msgtype) for c, _, raw in r.messages()]
    assert counts == {synth.CAMERA_TOPIC: LEN, synth.ODOM_TOPIC: (LEN - 1) * 5 + 1}
    assert len(msgs) == sum(counts.values())


def test_ingest_of_the_bags_reproduces_the_dataset(recording, tmp_path):
    from data_tools.ingest import IngestConfig, ingest

    root, _ = recording
    names = synth.traj_names(SEED, N_TRAJ)
    stop = 0.05
    # keep stops and short pieces: only backward motion is dropped (NoMaD/NWM's rule)
    cfg = IngestConfig(out=str(tmp_path / "ing"), min_length=1, stop_speed=stop, stop_duration=1e6)
    summaries, errors = ingest([root / "bags" / n for n in names], cfg, log=lambda *a: None)
    assert not errors
    for i, (name, s) in enumerate(zip(names, summaries)):
        d = _load(root / "ds", name)
        pos, yaw = d["position"], d["yaw"]
        start_s = (synth.BAG_START_NS + i * 3600 * 10**9) / 1e9
        kept = []
        for t in s["trajectories"]:
            idx = np.rint((np.asarray(t["stamps"]) - start_s) * 4).astype(int)
            assert np.all(np.diff(idx) == 1)
            got = _load(tmp_path / "ing", t["name"])
            np.testing.assert_allclose(got["position"], pos[idx], rtol=0, atol=1e-9)
            np.testing.assert_allclose(np.remainder(got["yaw"] - yaw[idx] + np.pi, 2 * np.pi) - np.pi, 0, atol=1e-9)
            for k, j in enumerate(idx):
                assert (tmp_path / "ing" / t["name"] / f"{k}.jpg").read_bytes() == (root / "ds" / name / f"{j}.jpg").read_bytes()
            kept.extend(idx.tolist())
        # the dropped frames are exactly those moving backwards over the next period
        a = np.r_[np.arange(LEN - 1), LEN - 2]
        dxy = pos[a + 1] - pos[a]
        forward = (dxy[:, 0] * np.cos(yaw[a]) + dxy[:, 1] * np.sin(yaw[a])) * 4.0
        assert sorted(kept) == [k for k in range(LEN) if not forward[k] < -stop]
