"""Metrics sinks: TensorBoard event files read back by TensorBoard's own reader, and `mwm plot`."""

import json
import math
import struct
from pathlib import Path

import cv2
import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

from mwmjax.cli import main
from mwmjax.errors import MWMError
from mwmjax.evaluate import charts
from mwmjax.train import sinks

ROOT = Path(__file__).resolve().parents[1]
TINY = ROOT / "experiments" / "configs" / "tiny_stage1.yaml"


def _read(folder) -> EventAccumulator:
    acc = EventAccumulator(str(folder))
    acc.Reload()
    return acc


def test_crc32c_check_value_and_the_tfrecord_mask():
    assert sinks.crc32c(b"123456789") == 0xE3069283  # the CRC-32C (Castagnoli) check value
    assert sinks.crc32c(b"") == 0
    c = sinks.crc32c(b"abc")
    assert sinks.masked_crc32c(b"abc") == (((c >> 15) | (c << 17)) + 0xA282EAD8) & 0xFFFFFFFF
    rec = sinks.record_bytes(b"xyz")
    assert struct.unpack("<Q", rec[:8])[0] == 3 and rec[12:15] == b"xyz" and len(rec) == 8 + 4 + 3 + 4


def test_tensorboard_reads_the_events_back(tmp_path):
    w = sinks.TensorBoardWriter(tmp_path / "tb")
    w.add({"step": 1, "loss": 0.5, "grad_norm": 3.0, "eval": {"lpips_1s": 0.25, "note": "text"}})
    w.add({"step": 2, "loss": None, "grad_norm": float("inf")})  # a null is left out, Inf is kept
    w.add({"step": 7, "loss": 0.125, "flag": True})
    w.close()
    acc = _read(tmp_path / "tb")
    assert sorted(acc.Tags()["scalars"]) == ["eval/lpips_1s", "grad_norm", "loss"]
    assert [(e.step, e.value) for e in acc.Scalars("loss")] == [(1, 0.5), (7, 0.125)]
    assert [e.step for e in acc.Scalars("grad_norm")] == [1, 2] and math.isinf(acc.Scalars("grad_norm")[1].value)
    assert acc.Scalars("eval/lpips_1s")[0].value == pytest.approx(0.25)
    assert w.path.name.startswith("events.out.tfevents.")


def test_large_steps_and_negative_values_survive():
    ev = sinks.event_bytes(1.0, 2**40, values={"x": -1.5})
    assert len(ev) > 0
    assert sinks._varint(300) == b"\xac\x02" and sinks._varint(-1) == b"\xff" * 9 + b"\x01"


@pytest.mark.long
def test_train_with_log_tensorboard_and_plot(tmp_path, capsys):
    run = tmp_path / "run"
    assert main(["train", "stage1", "--config", str(TINY), "--out", str(run), "--steps", "3", "--no-progress",
                 "--log", "tensorboard"]) == 0
    rows = [r for r in sinks.read_jsonl(run / "metrics.jsonl") if "loss" in r]
    acc = _read(run / "tensorboard")
    got = [(e.step, e.value) for e in acc.Scalars("loss")]
    assert [s for s, _ in got] == [r["step"] for r in rows] == [1, 2, 3]
    np.testing.assert_allclose([v for _, v in got], [r["loss"] for r in rows], rtol=1e-6)  # float32 in the file
    assert "grad_norm" in acc.Tags()["scalars"] and "compile_s" in acc.Tags()["scalars"]
    capsys.readouterr()
    assert main(["plot", str(run)]) == 0
    png = Path(capsys.readouterr().out.strip())
    img = cv2.imread(str(png))
    n_charts = len([t for t in sinks.curves(sinks.read_jsonl(run / "metrics.jsonl")) if t not in ("compile_s", "k")])
    assert png == run / "curves.png" and img.shape[1] == 2 * 640 + 3 * 6
    assert img.shape[0] == -(-n_charts // 2) * (400 + 6) + 6


def test_plot_overlays_a_sweeps_runs_and_refuses_an_empty_folder(tmp_path):
    from mwmjax.commands import plot

    for name, scale in (("a", 1.0), ("b", 2.0)):
        d = tmp_path / "sw" / "runs" / name
        d.mkdir(parents=True)
        for s in range(1, 5):
            sinks.append_jsonl(d / "metrics.jsonl", {"step": s, "loss": scale / s, "steps_per_s": 3.0})
    assert set(plot.run_files(tmp_path / "sw")) == {"a", "b"}
    img = plot.figure(tmp_path / "sw")
    assert img.shape == (406 + 6, 2 * 646 + 6, 3)  # two charts (loss, steps_per_s) side by side
    with pytest.raises(MWMError, match="no metrics.jsonl"):
        plot.run_files(tmp_path / "nothing")


def test_curves_collect_every_number_by_step():
    rows = [{"step": 1, "compile_s": 2.0}, {"step": 1, "loss": 1.0}, {"step": 2, "loss": None},
            {"step": 3, "loss": 0.5, "eval": {"lpips": 0.3}}, {"diverged": {"step": 4}}]
    assert sinks.curves(rows) == {"compile_s": ([1], [2.0]), "loss": ([1, 3], [1.0, 0.5]), "eval/lpips": ([3], [0.3])}


@settings(max_examples=60, deadline=None)
@given(st.floats(-1e6, 1e6), st.floats(1e-3, 1e6))
@example(lo=-5.960464477539063e-08, width=201.0)  # a bound a float's noise below a tick
def test_nice_ticks_cover_the_range_with_round_equal_steps(lo, width):
    hi = lo + width
    t = charts.nice_ticks(lo, hi)
    steps = np.diff(t)
    # covered up to 1e-9 of a tick spacing (plus float rounding of the ticks themselves)
    slack = 1e-9 * steps[0] + 1e-12 * max(1, abs(lo), abs(hi))
    assert t[0] <= lo + slack and t[-1] >= hi - slack
    assert np.allclose(steps, steps[0], rtol=1e-6)
    mant = steps[0] / 10 ** math.floor(math.log10(steps[0]))
    assert min(abs(mant - m) for m in (1, 2, 5, 10)) < 1e-6
    assert 2 <= len(t) <= 12


def test_line_chart_draws_lines_and_tolerates_gaps():
    x = np.arange(10.0)
    y = np.where(x == 4, np.nan, 1.0 + x)
    img = charts.line_chart({"a": (x, y), "b": (x, 2 * x + 1)}, "t", size=(320, 200), log_y=True)
    assert img.shape == (200, 320, 3) and img.dtype == np.uint8
    first, second = charts.PALETTE[0], charts.PALETTE[1]
    assert (img == first).all(-1).sum() > 50 and (img == second).all(-1).sum() > 50  # both lines drawn in their colours
    empty = charts.line_chart({"a": (x, np.full(10, np.nan))}, "t", size=(320, 200))
    assert (empty != 255).any()  # the title and the "no finite values" note only
    assert (empty == first).all(-1).sum() == 0


def test_jsonl_rows_are_strict_and_read_back():
    import tempfile

    with tempfile.TemporaryDirectory() as d:
        p = Path(d) / "m.jsonl"
        sinks.append_jsonl(p, {"step": 1, "x": float("nan")})
        assert json.loads(p.read_text()) == {"step": 1, "x": None} and sinks.read_jsonl(p) == [{"step": 1, "x": None}]


def test_sample_grids_carry_a_title_band_above_the_same_pixels(tmp_path):
    from mwmjax.train import loop

    rng = np.random.default_rng(0)
    rows = [[rng.uniform(-1, 1, (16, 16, 3)).astype(np.float32) for _ in range(3)] for _ in range(2)]
    loop.write_grid(tmp_path / "plain.png", rows)
    loop.write_grid(tmp_path / "titled.png", rows, "stage1 | step 4", "context | prediction | truth")
    plain, titled = cv2.imread(str(tmp_path / "plain.png")), cv2.imread(str(tmp_path / "titled.png"))
    band = titled.shape[0] - plain.shape[0]
    assert titled.shape[1] == plain.shape[1] and band > 20
    np.testing.assert_array_equal(titled[band:], plain)
    assert (titled[:band] != 255).any()  # the title is drawn
