"""Speed and yaw-rate statistics of trajectories (mwmjax.data.motion, `mwm data stats`)."""

import json
import pickle

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from mwmjax.cli import main
from mwmjax.data.motion import motion_stats, window_rates
from mwmjax.errors import MWMError


def unicycle(v: float, w: float, n: int, fps: float, start=(0.0, 0.0, 0.0)) -> np.ndarray:
    """Exact poses of a unicycle at speed v and yaw rate w, sampled at fps."""
    t = np.arange(n) / fps
    x0, y0, th0 = start
    th = th0 + w * t
    if w == 0:
        x, y = x0 + v * t * np.cos(th0), y0 + v * t * np.sin(th0)
    else:
        x = x0 + v / w * (np.sin(th) - np.sin(th0))
        y = y0 - v / w * (np.cos(th) - np.cos(th0))
    return np.stack([x, y, (th + np.pi) % (2 * np.pi) - np.pi], -1)


def test_straight_driving_and_turning_in_place_give_their_own_rates():
    v, w = window_rates(unicycle(0.8, 0.0, 40, 4.0, (1.0, 2.0, 3.0)), fps=4.0, window_s=1.0)
    assert v.shape == w.shape == (36,)
    np.testing.assert_allclose(v, 0.8, rtol=1e-9)
    np.testing.assert_allclose(w, 0.0, atol=1e-12)
    v, w = window_rates(unicycle(0.0, -1.2, 40, 4.0, (0.0, 0.0, 3.1)), fps=4.0, window_s=1.0)
    np.testing.assert_allclose(v, 0.0, atol=1e-12)
    np.testing.assert_allclose(w, 1.2, rtol=1e-9)  # the yaw crosses ±π: the wrap keeps the rate


def test_an_arc_moves_by_its_chord():
    """Speed is the displacement over the window: on an arc of radius R the chord 2R·sin(wT/2) per T."""
    v, w = window_rates(unicycle(1.0, 1.0, 20, 4.0), fps=4.0, window_s=2.0)
    np.testing.assert_allclose(v, 2 * np.sin(1.0) / 2.0, rtol=1e-9)
    np.testing.assert_allclose(w, 1.0, rtol=1e-9)


@settings(max_examples=40, deadline=None)
@given(st.floats(-np.pi, np.pi), st.floats(-50, 50), st.floats(-50, 50), st.integers(0, 2**31 - 1))
def test_rates_do_not_depend_on_where_the_map_puts_the_robot(angle, tx, ty, seed):
    rng = np.random.default_rng(seed)
    poses = np.cumsum(rng.normal(0, [0.2, 0.2, 0.3], (30, 3)), 0)
    c, s = np.cos(angle), np.sin(angle)
    moved = np.stack([c * poses[:, 0] - s * poses[:, 1] + tx, s * poses[:, 0] + c * poses[:, 1] + ty,
                      poses[:, 2] + angle], -1)
    for a, b in zip(window_rates(poses, 4.0, 0.5), window_rates(moved, 4.0, 0.5)):
        np.testing.assert_allclose(a, b, rtol=1e-7, atol=1e-9)


def test_stats_pool_every_window_and_count_stops_and_fast_turns():
    trajs = [unicycle(1.0, 0.0, 9, 4.0), unicycle(0.0, 1.0, 9, 4.0)]  # 5 windows each
    s = motion_stats(trajs, fps=4.0, window_s=1.0)
    assert (s["windows"], s["trajectories"]) == (10, 2)
    assert s["speed"]["mean"] == pytest.approx(0.5) and s["yaw_rate"]["mean"] == pytest.approx(0.5)
    assert s["stationary_fraction"] == pytest.approx(0.5) and s["fast_turn_fraction"] == pytest.approx(0.5)
    assert s["speed"]["unit"] == "m/s" and s["yaw_rate"]["p99"] == pytest.approx(1.0)


def test_bad_input_is_named():
    with pytest.raises(MWMError, match=r"poses must be \(N, 3\)"):
        window_rates(np.zeros((5, 2)), 4.0)
    with pytest.raises(MWMError, match="spans no frame"):
        window_rates(np.zeros((5, 3)), 4.0, 0.1)
    with pytest.raises(MWMError, match="nothing to measure"):
        motion_stats([np.zeros((3, 3))], 4.0, 1.0)


def test_cli_measures_a_folder_and_the_built_in_operator(tmp_path, capsys):
    root = tmp_path / "data"
    for i, (v, w) in enumerate([(0.5, 0.0), (1.5, 0.0)]):
        d = root / f"traj_{i}"
        d.mkdir(parents=True)
        p = unicycle(v, w, 12, 4.0)
        for t in range(12):
            cv2.imwrite(str(d / f"{t}.jpg"), np.zeros((8, 8, 3), np.uint8))
        with open(d / "traj_data.pkl", "wb") as f:
            pickle.dump({"position": p[:, :2], "yaw": p[:, 2]}, f)
    assert main(["data", "stats", str(root), "--dataset", "recon"]) == 0
    s = json.loads(capsys.readouterr().out)
    assert s["windows"] == 16 and s["speed"]["mean"] == pytest.approx(1.0) and s["source"] == str(root)
    assert main(["data", "stats", "--sim", "3", "--num-traj", "2", "--traj-len", "12"]) == 0
    s = json.loads(capsys.readouterr().out)
    assert s["trajectories"] == 2 and s["windows"] == 16 and 0 < s["speed"]["p99"] < 1.5
