"""mwmjax.data: NWM action maths (fixture parity), dataset specs, the NWM folder format, the image
transform, the sample builders, and the deterministic resumable batch iterator."""

from __future__ import annotations

import json
import logging
import math
import pickle

import cv2
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from mwmjax.data import actions as A
from mwmjax.data import transforms as T
from mwmjax.data.loader import BatchIterator
from mwmjax.data.nwm_format import (
    ArrayDataset,
    BadFrameError,
    NWMFolderDataset,
    TrajectoryDataset,
)
from mwmjax.data.samples import AccSamples, PlanningSamples, RolloutSamples, Stage1Samples
from mwmjax.dataset_spec import DatasetSpec, builtin_specs, load_dataset_spec
from mwmjax.errors import MWMError

SIM = load_dataset_spec("sim")


# ============================================================================ fixtures and helpers
@pytest.fixture(scope="module")
def nwm(fixtures):
    d = np.load(fixtures / "actions_nwm.npz")
    return {k: d[k] for k in d.files}


def random_walk(rng, n):
    """(n, 3) poses of a plausible robot path (forward steps, slow turns), world frame."""
    yaw = np.cumsum(rng.normal(0, 0.2, n)) + rng.uniform(-np.pi, np.pi)
    step = rng.uniform(0.05, 0.3, n)
    xy = np.cumsum(np.stack([step * np.cos(yaw), step * np.sin(yaw)], 1), 0) + rng.normal(0, 5, 2)
    return np.concatenate([xy, yaw[:, None]], 1)


def coded_frames(n, hw=(4, 4), traj=0):
    """(n, H, W, 3) frames whose value encodes (traj, frame): v = traj/10 + t/1000 - 0.9."""
    v = traj / 10 + np.arange(n) / 1000 - 0.9
    return np.broadcast_to(v[:, None, None, None], (n, *hw, 3)).astype(np.float32).copy()


def decode_t(frames, traj=0):
    return np.rint((frames[..., 0, 0, 0] + 0.9 - traj / 10) * 1000).astype(int)


@pytest.fixture(scope="module")
def arrays():
    rng = np.random.default_rng(0)
    lens = [90, 60, 130]
    poses = [random_walk(rng, n) for n in lens]
    frames = [coded_frames(n, traj=i) for i, n in enumerate(lens)]
    return ArrayDataset(frames, poses), poses


def gray_jpeg(level: int, w=32, h=24) -> bytes:
    ok, buf = cv2.imencode(".jpg", np.full((h, w, 3), level, np.uint8), [cv2.IMWRITE_JPEG_QUALITY, 95])
    assert ok
    return buf.tobytes()


def write_traj(root, name, poses, *, yaw_shape="flat", w=32, h=24):
    d = root / name
    d.mkdir(parents=True)
    for t in range(len(poses)):
        (d / f"{t}.jpg").write_bytes(gray_jpeg(int(t * 7 % 256), w, h))
    yaw = poses[:, 2] if yaw_shape == "flat" else poses[:, 2:3]
    with open(d / "traj_data.pkl", "wb") as f:
        pickle.dump({"position": poses[:, :2].copy(), "yaw": yaw.copy()}, f)
    return d


def make_folder(tmp_path, lens=(20, 25, 18), layout="ours", split="train"):
    rng = np.random.default_rng(1)
    root = tmp_path / "data"
    names = [f"traj_{i:02d}" for i in range(len(lens))]
    poses = {n: random_walk(rng, k) for n, k in zip(names, lens)}
    for n in names:
        write_traj(root, n, poses[n])
    if layout == "ours":
        sdir = root / split
    elif layout == "nwm_beside":
        sdir = tmp_path / "data_splits" / "scand" / split
    else:  # nwm_inside
        sdir = root / "data_splits" / "scand" / split
    sdir.mkdir(parents=True, exist_ok=True)
    (sdir / "traj_names.txt").write_text("\n".join(names) + "\n\n")
    return root, names, poses


SMALL_STAGE1 = dict(context_size=4, goals_per_obs=3, min_goal_offset=-6, max_goal_offset=6, len_traj_pred=6)


# ============================================================================ action maths
def test_actions_match_nwm_fixture(nwm):
    poses = np.concatenate([nwm["positions"], nwm["yaw"][:, None]], 1)
    acts = A.relative_poses(poses[1:], poses[0], float(nwm["metric_waypoint_spacing"]))
    np.testing.assert_allclose(acts, nwm["actions"], rtol=0, atol=1e-9)
    norm = A.normalize_actions(acts, nwm["action_min"], nwm["action_max"])
    np.testing.assert_allclose(norm, nwm["actions_normalized"], rtol=0, atol=1e-9)
    np.testing.assert_allclose(A.get_delta(norm), nwm["delta"], rtol=0, atol=1e-9)


def test_cem_matches_nwm_fixture_numpy(nwm):
    deltas = A.cem_deltas(nwm["cem_samples"], len_traj_pred=8)
    assert isinstance(deltas, np.ndarray) and deltas.dtype == np.float32 and deltas.shape == (5, 8, 3)
    np.testing.assert_allclose(deltas, nwm["cem_deltas"], rtol=0, atol=1e-6)
    pos, yaw = A.get_action(nwm["cem_deltas"])
    np.testing.assert_allclose(pos, nwm["cem_pred_actions"], rtol=0, atol=1e-6)
    np.testing.assert_allclose(yaw, nwm["cem_pred_yaw"], rtol=0, atol=1e-6)


def test_cem_matches_nwm_fixture_jitted(nwm):
    deltas = jax.jit(A.cem_deltas, static_argnums=1)(jnp.asarray(nwm["cem_samples"]), 8)
    assert isinstance(deltas, jax.Array) and deltas.dtype == jnp.float32
    np.testing.assert_allclose(np.asarray(deltas), nwm["cem_deltas"], rtol=0, atol=1e-6)
    pos, yaw = jax.jit(A.get_action)(deltas)
    np.testing.assert_allclose(np.asarray(pos), nwm["cem_pred_actions"], rtol=0, atol=1e-6)
    np.testing.assert_allclose(np.asarray(yaw), nwm["cem_pred_yaw"], rtol=0, atol=1e-6)


def test_cem_structure():
    s = np.array([[0.1, -0.2, 0.5], [-0.3, 0.4, -0.25]], np.float32)
    d = A.cem_deltas(s, len_traj_pred=5)
    np.testing.assert_array_equal(d[:, :, :2], np.repeat(s[:, None, :2], 5, 1))  # constant normalised xy
    np.testing.assert_array_equal(d[:, 1:-1, 2], 0)  # a straight line turns only at its start...
    step = A.unnormalize_data(s[:, :2])
    np.testing.assert_allclose(d[:, 0, 2], np.arctan2(step[:, 1], step[:, 0]), atol=1e-6)
    np.testing.assert_allclose(d[:, -1, 2], s[:, 2] * np.pi, atol=1e-6)  # ...and at its end by sample·π


angles = st.floats(-50, 50, allow_nan=False)


@settings(deadline=None)
@given(angles, angles)
def test_angle_difference_wraps(a, b):
    d = A.angle_difference(a, b)
    assert -np.pi - 1e-12 <= d < np.pi + 1e-12
    assert math.isclose(math.cos(d), math.cos(b - a), abs_tol=1e-9) and math.isclose(math.sin(d), math.sin(b - a), abs_tol=1e-9)


@settings(deadline=None)
@given(hnp.arrays(np.float64, (6, 2), elements=st.floats(-1, 1)))
def test_normalize_roundtrip(x):
    np.testing.assert_allclose(A.normalize_data(A.unnormalize_data(x)), x, atol=1e-12)
    np.testing.assert_allclose(A.unnormalize_data(np.array([-1.0, 1.0])[:, None].repeat(2, 1)), [A.ACTION_MIN, A.ACTION_MAX])


@settings(deadline=None)
@given(hnp.arrays(np.float64, (3, 7, 3), elements=st.floats(-100, 100)))
def test_delta_cumsum_is_identity(a):
    np.testing.assert_allclose(np.cumsum(A.get_delta(a), axis=-2), a, atol=1e-9)


@settings(max_examples=50, deadline=None)
@given(st.integers(0, 2**31 - 1), st.floats(-np.pi, np.pi), st.floats(-20, 20), st.floats(-20, 20))
def test_relative_poses_rigid_invariance(seed, rot, tx, ty):
    poses = random_walk(np.random.default_rng(seed), 12)
    c, s = np.cos(rot), np.sin(rot)
    moved = np.stack([c * poses[:, 0] - s * poses[:, 1] + tx, s * poses[:, 0] + c * poses[:, 1] + ty, poses[:, 2] + rot], 1)
    a1 = A.relative_poses(poses, poses[3], 0.38)
    a2 = A.relative_poses(moved, moved[3], 0.38)
    np.testing.assert_allclose(a1[:, :2], a2[:, :2], atol=1e-9)
    np.testing.assert_allclose(np.cos(a1[:, 2] - a2[:, 2]), 1, atol=1e-9)
    np.testing.assert_allclose(a1[3], 0, atol=1e-12)
    # distance is preserved, in spacing units
    np.testing.assert_allclose(np.hypot(a1[:, 0], a1[:, 1]) * 0.38, np.hypot(*(poses[:, :2] - poses[3, :2]).T), atol=1e-9)


def test_local_frame_convention():
    # facing +y (yaw π/2), a point one metre along +y is straight ahead (+x local), one along −x is to the left (+y)
    a = A.relative_poses(np.array([[0.0, 1.0, np.pi / 2], [-1.0, 0.0, np.pi]]), np.array([0.0, 0.0, np.pi / 2]), 1.0)
    np.testing.assert_allclose(a, [[1, 0, 0], [0, 1, np.pi / 2]], atol=1e-12)


# ============================================================================ dataset specs
def test_builtin_specs_match_nwm():
    specs = builtin_specs()
    want = {"scand": 0.38, "recon": 0.25, "tartan_drive": 0.72, "sacson": 0.255, "go_stanford": 0.12, "sim": 0.25}
    assert {k: v.metric_waypoint_spacing for k, v in specs.items()} == want
    for s in specs.values():
        assert s.action_min == (-2.5, -4.0) and s.action_max == (5.0, 4.0) and s.fps == 4 and s.context_spacing == 1
    assert specs["scand"].cem_mu == (-0.25, 0.0, 0.0) and specs["scand"].cem_var_scale == (0.04, 0.1, 0.1)
    assert load_dataset_spec("HuRoN") == specs["sacson"] and load_dataset_spec("tartan-drive") == specs["tartan_drive"]
    hash(specs["scand"])  # usable as a jit static argument


def test_spec_from_files(tmp_path):
    one = tmp_path / "mybot.yaml"
    one.write_text("metric_waypoint_spacing: 0.5\naction_min: [-1, -2]\naction_max: [3, 2]\nfps: 10\ncontext_spacing: 2\n")
    s = load_dataset_spec(one)
    assert (s.name, s.metric_waypoint_spacing, s.action_min, s.fps, s.context_spacing) == ("mybot", 0.5, (-1.0, -2.0), 10.0, 2)
    table = tmp_path / "t.yaml"
    table.write_text("a: {metric_waypoint_spacing: 0.1}\nb: {metric_waypoint_spacing: 0.2}\n")
    assert load_dataset_spec(table, name="b").metric_waypoint_spacing == 0.2
    with pytest.raises(MWMError, match="several"):
        load_dataset_spec(table)
    bad = tmp_path / "bad.yaml"
    bad.write_text("metric_waypoint_spacing: 0.5\nfsp: 4\n")
    with pytest.raises(MWMError, match="unknown keys.*fsp"):
        load_dataset_spec(bad)
    with pytest.raises(MWMError, match="unknown dataset 'nope'"):
        load_dataset_spec("nope")
    with pytest.raises(MWMError, match="action_max"):
        DatasetSpec("x", 0.3, action_min=(1.0, 0.0), action_max=(0.0, 1.0))


# ============================================================================ image transform
def test_transform_shape_range_rgb():
    bgr = np.zeros((480, 640, 3), np.uint8)
    bgr[..., 2] = 255  # pure red in OpenCV's BGR
    out = T.preprocess_bgr(bgr, 224)
    assert out.shape == (224, 224, 3) and out.dtype == np.float32
    np.testing.assert_array_equal(out[..., 0], 1.0)
    np.testing.assert_array_equal(out[..., 1:], -1.0)
    noise = np.random.default_rng(0).integers(0, 256, (300, 500, 3), dtype=np.uint8)
    out = T.preprocess(noise, (64, 48))
    assert out.shape == (64, 48, 3) and out.min() >= -1 and out.max() <= 1
    # torchvision's exact values: (x / 255 − 0.5) / 0.5 in float32
    want = (np.float32(128) / np.float32(255) - np.float32(0.5)) / np.float32(0.5)
    assert T.preprocess(np.full((30, 40, 3), 128, np.uint8), 10)[0, 0, 0] == want


def test_center_crop_boxes():
    assert T.center_crop_box(480, 640) == (0, 0, 480, 640)  # 4:3: untouched
    assert T.center_crop_box(360, 640) == (0, 80, 360, 480)  # 16:9: sides cut
    assert T.center_crop_box(400, 300) == (88, 0, 225, 300)  # portrait: torchvision's round(87.5) = 88
    assert T.center_crop_box(400, 500) == (12, 0, 375, 500)  # landscape narrower than 4:3: height cut, never padded


def test_crop_removes_side_bands_before_resize():
    img = np.full((360, 640, 3), 100, np.uint8)
    img[:, :80] = 255
    img[:, -80:] = 0
    out = T.preprocess(img, 56)
    np.testing.assert_array_equal(out, T.to_unit_range(np.full((56, 56, 3), 100, np.uint8)))
    # and the crop really is centred on the rest: mark the first kept column
    img[:, 80] = 0
    assert T.center_crop(img)[:, 0, 0].max() == 0 and T.center_crop(img).shape == (360, 480, 3)


def test_resize_filters():
    rng = np.random.default_rng(0)
    big = rng.integers(0, 256, (480, 640, 3), dtype=np.uint8)
    np.testing.assert_array_equal(T.resize(big, 224), cv2.resize(big, (224, 224), interpolation=cv2.INTER_AREA))
    small = rng.integers(0, 256, (24, 32, 3), dtype=np.uint8)
    np.testing.assert_array_equal(T.resize(small, 64), cv2.resize(small, (64, 64), interpolation=cv2.INTER_LINEAR))


def test_reduced_decode(tmp_path):
    rng = np.random.default_rng(0)
    low = rng.integers(0, 256, (30, 40, 3), dtype=np.uint8)
    img = cv2.resize(low, (640, 480), interpolation=cv2.INTER_CUBIC)
    big, small = tmp_path / "big.jpg", tmp_path / "small.jpg"
    cv2.imwrite(str(big), img)
    cv2.imwrite(str(small), img[:24, :32])
    full, fast = T.load_frame(big, 224), T.load_frame(big, 224, reduced_decode=True)
    assert fast.shape == full.shape == (224, 224, 3)
    assert 0 < np.abs(fast - full).mean() < 2 / 127.5  # a different but close decode
    # half size would not cover the model size: decoded in full, identical
    np.testing.assert_array_equal(T.load_frame(small, 16, reduced_decode=True), T.load_frame(small, 16))


def test_decode_rejects_corrupt_and_truncated():
    good = gray_jpeg(50)
    assert T.decode_bgr(good).shape == (24, 32, 3)
    assert T.decode_bgr(b"not an image at all") is None
    assert T.decode_bgr(b"") is None
    assert T.decode_bgr(good[: len(good) // 2]) is None  # OpenCV would decode it half grey


# ============================================================================ NWM folder format
@pytest.mark.parametrize("layout", ["ours", "nwm_beside", "nwm_inside"])
def test_folder_dataset_reads_layouts(tmp_path, layout):
    root, names, poses = make_folder(tmp_path, layout=layout)
    ds = NWMFolderDataset(root, "train", "scand", image_size=16)
    assert isinstance(ds, TrajectoryDataset)
    assert ds.num_trajectories == 3 and [ds.traj_len(i) for i in range(3)] == [20, 25, 18]
    for i, n in enumerate(names):
        np.testing.assert_array_equal(ds.poses(i), poses[n])
    fr = ds.frames(1, [0, 3, 3, 5])
    assert fr.shape == (4, 16, 16, 3) and fr.dtype == np.float32
    for k, t in enumerate([0, 3, 3, 5]):  # JPEG of a flat grey level comes back within a couple of levels
        np.testing.assert_allclose(fr[k], (t * 7 % 256) / 127.5 - 1, atol=3 / 127.5)


def test_folder_dataset_split_forms(tmp_path):
    root, names, _ = make_folder(tmp_path)
    assert NWMFolderDataset(root, None, "scand", 16).num_trajectories == 3  # every folder with traj_data.pkl
    assert NWMFolderDataset(root, str(root / "train" / "traj_names.txt"), "scand", 16).num_trajectories == 3
    (root / "test").mkdir()
    (root / "test" / "traj_names.txt").write_text(names[1] + "\n")
    assert NWMFolderDataset(root, "test", "scand", 16).traj_len(0) == 25
    with pytest.raises(MWMError, match="no split file for split 'val'.*data_splits"):
        NWMFolderDataset(root, "val", "scand", 16)
    with pytest.raises(MWMError, match="does not exist"):
        NWMFolderDataset(tmp_path / "nowhere", "train", "scand", 16)


def test_folder_dataset_yaw_column_and_object_arrays(tmp_path):
    root = tmp_path / "d"
    poses = random_walk(np.random.default_rng(3), 12)
    write_traj(root, "a", poses, yaw_shape="column")
    d = root / "b"
    d.mkdir()
    for t in range(12):
        (d / f"{t}.jpg").write_bytes(gray_jpeg(10))
    with open(d / "traj_data.pkl", "wb") as f:  # go_stanford-style: one small array per row
        pos = np.empty(12, dtype=object)
        for t in range(12):
            pos[t] = poses[t, :2].copy()
        pickle.dump({"position": pos, "yaw": np.array([np.array([y]) for y in poses[:, 2]], dtype=object)}, f)
    ds = NWMFolderDataset(root, None, "go_stanford", 16)
    np.testing.assert_allclose(ds.poses(0), poses)
    np.testing.assert_allclose(ds.poses(1), poses)


def test_folder_and_arrays_feed_the_same_builders(tmp_path):
    root, names, poses = make_folder(tmp_path)
    folder = NWMFolderDataset(root, "train", "scand", 16)
    arrays = ArrayDataset([folder.frames(i, range(folder.traj_len(i))) for i in range(3)], [poses[n] for n in names])
    b = Stage1Samples(load_dataset_spec("scand"), **SMALL_STAGE1)
    a = BatchIterator(folder, b, 4, seed=5, num_workers=2)
    c = BatchIterator(arrays, b, 4, seed=5, num_workers=0)
    for _ in range(3):
        x, y = next(a), next(c)
        for k in x:
            np.testing.assert_array_equal(x[k], y[k])
    a.close()


# ============================================================================ sample builders
def test_stage1_samples(arrays):
    ds, poses = arrays
    b = Stage1Samples(SIM, goals_per_obs=4)  # NWM defaults: [-64, 64], ctx 4, index margin 64
    idx = b.index(ds, "skip")
    assert set(idx[:, 0]) == {0, 2}  # the 60-frame trajectory is too short for a 64-frame margin
    rng = np.random.default_rng(0)
    seen = set()
    for row in idx[rng.choice(len(idx), 60)]:
        i, t, lo, hi = row
        s = b.sample(ds, row, rng)
        assert s["obs"].shape == (4, 4, 4, 3) and s["goals"].shape == (4, 4, 4, 3)
        assert s["actions"].shape == (4, 3) and s["rel_t"].shape == (4,) and s["actions"].dtype == np.float32
        np.testing.assert_array_equal(decode_t(s["obs"], i), np.arange(t - 3, t + 1))
        goal_t = decode_t(s["goals"], i)
        offsets = goal_t - t
        assert lo == max(-64, -t) and hi == min(64, ds.traj_len(i) - 1 - t)
        assert np.all((offsets >= lo) & (offsets <= hi))
        np.testing.assert_allclose(s["rel_t"], offsets / 128, atol=1e-7)
        want = A.normalize_actions(A.relative_poses(poses[i][goal_t], poses[i][t], SIM.metric_waypoint_spacing))
        np.testing.assert_allclose(s["actions"], want, atol=1e-5)
        seen.update(offsets.tolist())
    assert min(seen) < -20 and max(seen) > 20  # goals on both sides, as NWM


def test_context_spacing(arrays):
    ds, _ = arrays
    spec = DatasetSpec("spaced", 0.25, context_spacing=3)
    b = Stage1Samples(spec, **SMALL_STAGE1)
    idx = b.index(ds)
    assert idx[:, 1].min() == 9
    s = b.sample(ds, idx[0], np.random.default_rng(0))
    np.testing.assert_array_equal(decode_t(s["obs"]), [0, 3, 6, 9])


def test_rollout_samples(arrays):
    ds, poses = arrays
    b = RolloutSamples(SIM, num_future=16)
    idx = b.index(ds)
    for row in idx[:: len(idx) // 7]:
        i, t = row[:2]
        s = b.sample(ds, row)
        assert s["future"].shape == (16, 4, 4, 3) and s["deltas"].shape == (16, 3) and (s["traj"], s["t"]) == (i, t)
        np.testing.assert_array_equal(decode_t(s["future"], i), np.arange(t + 1, t + 17))
        cum = A.normalize_actions(A.relative_poses(poses[i][t + 1 : t + 17], poses[i][t], 0.25))
        np.testing.assert_allclose(np.cumsum(s["deltas"].astype(np.float64), 0), cum, atol=1e-5)
    assert idx[:, 1].max() == ds.traj_len(int(idx[-1, 0])) - 17  # the last frame used is the last frame


def test_planning_samples(arrays):
    ds, poses = arrays
    b = PlanningSamples(SIM)
    idx = b.index(ds)
    for row in idx[:: len(idx) // 5]:
        i, t = row[:2]
        s = b.sample(ds, row)
        assert s["goal"].shape == (4, 4, 3) and s["actions"].shape == (8, 3) and s["goal_pose"].shape == (3,)
        assert decode_t(s["goal"][None], i)[0] == t + 8
        np.testing.assert_allclose(s["actions"], A.relative_poses(poses[i][t + 1 : t + 9], poses[i][t], 0.25), atol=1e-5)
        np.testing.assert_array_equal(s["actions"][-1], s["goal_pose"])  # the goal is the last waypoint
        # planner convention: deltas of the normalised gt poses integrate back to the gt positions
        gt_deltas = A.get_delta(A.normalize_actions(s["actions"].astype(np.float64)))
        pos, _ = A.get_action(gt_deltas[None])
        unnorm_cum = np.cumsum(A.unnormalize_data(gt_deltas[:, :2]), 0)
        np.testing.assert_allclose(pos[0], unnorm_cum)


def test_acc_samples(arrays):
    ds, poses = arrays
    b = AccSamples(SIM, actions="nwm")  # N = 8 in a 16-frame window, NWM's rollout deltas
    idx = b.index(ds)
    rng = np.random.default_rng(1)
    firsts = set()
    for row in idx[rng.choice(len(idx), 50)]:
        i, t = row[:2]
        s = b.sample(ds, row, rng)
        assert s["targets"].shape == (8, 4, 4, 3) and s["deltas"].shape == (8, 3) and s["rel_t"].shape == (8,)
        offsets = decode_t(s["targets"], i) - t
        assert np.all(np.diff(offsets) > 0) and offsets[0] >= 1 and offsets[-1] <= 16  # sorted, distinct, in window
        np.testing.assert_allclose(np.cumsum(s["rel_t"]) * 128, offsets, atol=1e-4)  # rel_t = gap / 128
        cum = A.normalize_actions(A.relative_poses(poses[i][t + offsets], poses[i][t], 0.25))
        np.testing.assert_allclose(np.cumsum(s["deltas"].astype(np.float64), 0), cum, atol=1e-5)
        np.testing.assert_allclose(s["deltas"][0], cum[0], atol=1e-6)  # the first delta is from the current pose
        firsts.add(int(offsets[0]))
    assert len(firsts) > 2


def test_acc_samples_fixed_gap_and_relative_actions(arrays):
    """gap=4: the targets are the frames 4, 8, …, 32 ahead (the 1-fps rollout stride at 4 Hz) with
    rel_t 4/128 each; "relative" actions: each target's pose in the previous target's frame
    (the first in the current frame), normalised — Stage I's meaning, as MWM's code feeds it."""
    ds, poses = arrays
    b = AccSamples(SIM, num_future=8, window=32, gap=4)
    assert b.actions == "relative"
    rng = np.random.default_rng(2)
    idx = b.index(ds)
    for row in idx[rng.choice(len(idx), 10)]:
        i, t = row[:2]
        s = b.sample(ds, row, rng)
        offsets = decode_t(s["targets"], i) - t
        np.testing.assert_array_equal(offsets, 4 * np.arange(1, 9))
        np.testing.assert_allclose(s["rel_t"], 4 / 128)
        frames = np.concatenate([[t], t + offsets])
        for j in range(8):
            want = A.normalize_actions(A.relative_poses(poses[i][frames[j + 1]][None], poses[i][frames[j]], 0.25))[0]
            np.testing.assert_allclose(s["deltas"][j], want, atol=1e-5)
    # "relative" and "nwm" agree on the first step only
    nwm = AccSamples(SIM, num_future=8, window=32, gap=4, actions="nwm").sample(ds, idx[5], rng)
    rel = b.sample(ds, idx[5], rng)
    np.testing.assert_allclose(nwm["deltas"][0], rel["deltas"][0], atol=1e-6)
    assert not np.allclose(nwm["deltas"][1:], rel["deltas"][1:], atol=1e-3)
    with pytest.raises(MWMError, match="window"):
        AccSamples(SIM, num_future=8, window=16, gap=4)
    with pytest.raises(MWMError, match="actions"):
        AccSamples(SIM, actions="absolute")


def test_builders_are_pure(arrays):
    ds, _ = arrays
    np.random.seed(123)
    before = np.random.get_state()[1].copy()
    for b in (Stage1Samples(SIM), AccSamples(SIM)):
        row = b.index(ds, "skip")[7]
        x = b.sample(ds, row, np.random.default_rng(42))
        y = b.sample(ds, row, np.random.default_rng(42))
        for k in x:
            np.testing.assert_array_equal(x[k], y[k])
    np.testing.assert_array_equal(np.random.get_state()[1], before)  # global numpy RNG untouched


def test_short_trajectories_reported(arrays, caplog):
    ds, _ = arrays
    with pytest.raises(MWMError, match="array trajectory 1 has 60 frames, fewer than the 68 a Stage I sample needs"):
        Stage1Samples(SIM).index(ds, "error")
    with caplog.at_level(logging.WARNING, logger="mwmjax.data"):
        idx = Stage1Samples(SIM).index(ds, "skip")
    assert 1 not in idx[:, 0] and "array trajectory 1 has 60 frames" in caplog.text
    with pytest.raises(MWMError, match="no trajectory is long enough"):
        AccSamples(SIM, window=200).index(ds, "skip")


# ============================================================================ batch iterator
def collect(it, n):
    return [next(it) for _ in range(n)]


def assert_same_batches(xs, ys):
    assert len(xs) == len(ys)
    for x, y in zip(xs, ys):
        assert x.keys() == y.keys()
        for k in x:
            np.testing.assert_array_equal(x[k], y[k])


def test_batches_deterministic_across_threads(arrays):
    ds, _ = arrays
    b = Stage1Samples(SIM)
    runs = []
    for workers, prefetch in ((0, 1), (3, 4), (1, 2)):
        with BatchIterator(ds, b, 5, seed=7, num_workers=workers, prefetch=prefetch, on_bad="skip") as it:
            runs.append(collect(it, 6))
    assert_same_batches(runs[0], runs[1])
    assert_same_batches(runs[0], runs[2])
    assert not np.array_equal(runs[0][0]["rel_t"], runs[0][1]["rel_t"])  # consecutive batches are new samples
    with BatchIterator(ds, b, 5, seed=8, num_workers=0, on_bad="skip") as it:
        assert len(it.skipped) == 1 and "60 frames" in it.skipped[0]
        other = next(it)
    assert not np.array_equal(other["actions"], runs[0][0]["actions"])
    assert runs[0][0]["obs"].shape == (5, 4, 4, 4, 3) and runs[0][0]["rel_t"].shape == (5, 4)


def test_resume_gives_identical_batches(arrays):
    ds, _ = arrays
    b = AccSamples(SIM)
    kw = dict(seed=3, num_workers=2, prefetch=3)
    with BatchIterator(ds, b, 40, **kw) as it:
        bpe = it.batches_per_epoch
        uninterrupted = collect(it, 10)  # crosses an epoch boundary
    assert bpe < 10
    with BatchIterator(ds, b, 40, **kw) as it:
        collect(it, 5)
        state = json.loads(json.dumps(it.state_dict()))
    assert set(state) >= {"epoch", "position", "seed"}
    with BatchIterator(ds, b, 40, seed=999, num_workers=1) as resumed:
        resumed.load_state_dict(state)
        assert_same_batches(collect(resumed, 5), uninterrupted[5:])


def test_epochs_cover_index_once(arrays):
    ds, _ = arrays
    b = RolloutSamples(SIM, num_future=8)
    n = len(b.index(ds))
    with BatchIterator(ds, b, 16, seed=0, epochs=2, drop_last=False, num_workers=2) as it:
        batches = list(it)
    assert len(batches) == 2 * it.batches_per_epoch and batches[-1]["t"].shape[0] == n - 16 * (it.batches_per_epoch - 1)
    for e in range(2):
        ep = batches[e * it.batches_per_epoch : (e + 1) * it.batches_per_epoch]
        keys = sorted(zip(np.concatenate([x["traj"] for x in ep]).tolist(), np.concatenate([x["t"] for x in ep]).tolist()))
        assert len(keys) == n and len(set(keys)) == n
    first = np.concatenate([x["t"] for x in batches[: it.batches_per_epoch]])
    second = np.concatenate([x["t"] for x in batches[it.batches_per_epoch :]])
    assert not np.array_equal(first, second)  # reshuffled each epoch


def test_loader_state_checks(arrays):
    ds, _ = arrays
    with BatchIterator(ds, AccSamples(SIM), 8, num_workers=0) as it:
        state = it.state_dict()
    with BatchIterator(ds, AccSamples(SIM, window=10), 8, num_workers=0) as other:
        with pytest.raises(MWMError, match="index_size"):
            other.load_state_dict(state)
    with pytest.raises(MWMError, match="cannot fill one batch"):
        BatchIterator(ds, AccSamples(SIM), 10_000, num_workers=0)


# ============================================================================ bad data
def test_missing_frame(tmp_path, caplog):
    root, names, _ = make_folder(tmp_path)
    (root / names[1] / "7.jpg").unlink()
    with pytest.raises(MWMError, match=f"{names[1]}/7.jpg is missing"):
        NWMFolderDataset(root, "train", "scand", 16)
    with caplog.at_level(logging.WARNING, logger="mwmjax.data"):
        ds = NWMFolderDataset(root, "train", "scand", 16, on_bad="skip")
    assert ds.num_trajectories == 2 and names[1] not in [ds.traj_name(i).rsplit("/", 1)[-1] for i in range(2)]
    assert len(ds.skipped) == 1 and "7.jpg" in ds.skipped[0] and "7.jpg" in caplog.text


def test_nan_pose(tmp_path):
    root, names, poses = make_folder(tmp_path)
    p = poses[names[0]].copy()
    p[4, 1] = np.nan
    with open(root / names[0] / "traj_data.pkl", "wb") as f:
        pickle.dump({"position": p[:, :2], "yaw": p[:, 2]}, f)
    with pytest.raises(MWMError, match=f"{names[0]}/traj_data.pkl has a non-finite pose at row 4"):
        NWMFolderDataset(root, "train", "scand", 16)
    ds = NWMFolderDataset(root, "train", "scand", 16, on_bad="skip")
    assert ds.num_trajectories == 2 and "row 4" in ds.skipped[0]
    # and the in-memory dataset checks the same
    with pytest.raises(MWMError, match="non-finite pose at row 4"):
        ArrayDataset([coded_frames(20)], [p])
    assert ArrayDataset([coded_frames(20), coded_frames(20)], [p, poses[names[0]]], on_bad="skip").num_trajectories == 1


def test_malformed_traj_data(tmp_path):
    root, names, _ = make_folder(tmp_path)
    (root / names[2] / "traj_data.pkl").write_bytes(b"\x80\x04garbage")
    with pytest.raises(MWMError, match=f"{names[2]}/traj_data.pkl: damaged file .*truncated"):
        NWMFolderDataset(root, "train", "scand", 16)
    with open(root / names[2] / "traj_data.pkl", "wb") as f:
        pickle.dump({"position": np.zeros((5, 2)), "yaw": np.zeros(6)}, f)
    with pytest.raises(MWMError, match="position has 5 rows but yaw has 6"):
        NWMFolderDataset(root, "train", "scand", 16)
    (root / "train" / "traj_names.txt").write_text("ghost\n")
    with pytest.raises(MWMError, match="ghost does not exist"):
        NWMFolderDataset(root, "train", "scand", 16)


def test_corrupt_jpeg(tmp_path, caplog):
    root, names, _ = make_folder(tmp_path, lens=(30, 30))
    bad = root / names[0] / "12.jpg"
    bad.write_bytes(b"\xff\xd8 this is not a jpeg")
    trunc = root / names[1] / "3.jpg"
    trunc.write_bytes(trunc.read_bytes()[:200])
    ds = NWMFolderDataset(root, "train", "scand", 16)  # opening only stats the files
    with pytest.raises(BadFrameError, match="12.jpg cannot be decoded"):
        ds.frames(0, [11, 12])
    with pytest.raises(BadFrameError, match="3.jpg cannot be decoded"):
        ds.frames(1, [3])
    b = Stage1Samples(load_dataset_spec("scand"), **SMALL_STAGE1)
    with BatchIterator(ds, b, 8, seed=0, num_workers=2, on_bad="error") as it:
        with pytest.raises(MWMError, match="12.jpg|3.jpg"):
            collect(it, it.batches_per_epoch)
        failed_at = it.state_dict()
        with pytest.raises(MWMError, match="12.jpg|3.jpg"):
            next(it)  # the state still points at the failing batch, so a retry fails on it again
        assert it.state_dict() == failed_at
    runs = []
    for workers in (0, 2):
        with caplog.at_level(logging.WARNING, logger="mwmjax.data"):
            skipping = NWMFolderDataset(root, "train", "scand", 16, on_bad="skip")
            with BatchIterator(skipping, b, 8, seed=0, num_workers=workers) as it:
                runs.append(collect(it, it.batches_per_epoch))
                assert it.bad_frames > 0 and set(it.bad_paths) <= {str(bad), str(trunc)}
    assert "skipping bad frame" in caplog.text
    assert_same_batches(runs[0], runs[1])  # the replacement is deterministic


def test_data_check_command(tmp_path, capsys):
    import argparse

    from mwmjax.commands import data_check

    parser = argparse.ArgumentParser()
    data_check.register(parser.add_subparsers())
    root, names, _ = make_folder(tmp_path)
    args = parser.parse_args(["check", str(root), "--split", "train", "--decode", "--image-size", "16"])
    assert args.func(args) == 0
    assert "3 usable trajectories, 63 frames; 0 skipped" in capsys.readouterr().out
    (root / names[0] / "4.jpg").write_bytes(b"junk")
    (root / names[2] / "2.jpg").unlink()
    assert args.func(args) == 1
    out = capsys.readouterr().out
    assert f"{names[2]}/2.jpg is missing" in out and f"{names[0]}/4.jpg cannot be decoded" in out
