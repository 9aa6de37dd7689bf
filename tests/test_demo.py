"""`mwm demo --quick` end to end: the whole pipeline at toy size, report structure, finite numbers."""

import json

from mwmjax.cli import main
from mwmjax.demo import HORIZONS, ROWS, check_finite


def test_demo_quick_end_to_end(tmp_path, capsys):
    out = tmp_path / "report"
    assert main(["demo", "--quick", "--ablations", "--out", str(out), "--no-progress"]) == 0
    report = (out / "report.md").read_text()
    res = json.loads((out / "metrics.json").read_text())
    assert res["mode"] == "quick"
    names = list(res["rows"])
    assert len(names) == len(ROWS) == 4
    for name, row in res["rows"].items():
        assert name in report
        assert sorted(row["lpips"], key=lambda h: float(h[:-1])) == [f"{h}s" for h in HORIZONS]
        for mode in ("open", "closed"):
            m = row[mode]
            assert 0.0 <= m["sr"] <= 1.0 and m["ci"][0] <= m["sr"] <= m["ci"][1]
            assert m["ms_per_plan"] > 0 and m["ne"] >= 0
        assert row["ate"] >= 0 and row["rpe"] >= 0
    assert check_finite(res["rows"]) == [] and check_finite(res["claims"]) == []
    assert {c["verdict"] for c in res["claims"]} <= {"holds", "does not hold", "inconclusive"}
    assert "## The paper's claims, as measured here" in report
    for fig in res["figures"]:
        assert (out / fig).stat().st_size > 0 and fig in report
    assert any("rollout_" in f for f in res["figures"]) and any("nav_map" in f for f in res["figures"])
    assert "report.md" in capsys.readouterr().out
    abl = res["ablations"]
    assert set(abl) == {"Stage I only", "ACC loss L2 (latent)", "ACC loss L1 (latent)", "ACC loss LPIPS",
                        "context x̂0 (MWM code)", "context IC state (ICSD)", "ACC only (no Stage I)"}
    assert check_finite(abl) == [] and "## Ablations" in report


def test_check_finite_finds_nan():
    assert check_finite({"a": [1.0, {"b": float("nan")}], "c": 2}) == [".a[1].b"]
