"""The demo's claim logic on constructed numbers: each decision rule, its boundaries and its
inconclusive case. The rules, as `mwmjax.demo` states them:

- LPIPS "better" (lower is better): holds when the baseline exceeds MWM by more than 2·SE, does
  not hold when MWM exceeds the baseline by more than 2·SE, else inconclusive;
- LPIPS "no worse": holds when MWM exceeds the baseline by at most 2·SE, else does not hold;
- SE of a comparison: hypot of the two means' standard errors (unpaired);
- speed: holds when the 25-step baseline's ms per plan is at least 4x MWM's;
- success rate: inconclusive when the two Wilson intervals overlap (touching counts), else holds
  when MWM's SR is the higher.

Every case below is (inputs, expected verdict); a change of rule (e.g. paired intervals) changes
the table, not the tests' structure. Values are binary fractions, so the boundaries are exact.
"""

import pytest

from mwmjax import demo

B5, B25, M5 = "Stage I · DDIM 5", "Stage I · DDIM 25", "MWM · DDIM 5"
EPS = 2.0**-20  # "just beyond a boundary" (exact in binary: the differences below stay exact)


def _verdicts(claims: list[dict]) -> dict:
    return {c["claim"]: c["verdict"] for c in claims}


def _find(claims: list[dict], *words) -> dict:
    hits = [c for c in claims if all(w in c["claim"] for w in words)]
    assert len(hits) == 1, (words, [c["claim"] for c in claims])
    return hits[0]


def _rows(lpips=None, nav=None):
    """Rows as `run_demo` gives them to `claims`: per row lpips/lpips_se per horizon and, with
    nav, open/closed loop sr, ci and ms_per_plan."""
    lpips = lpips or {}
    rows = {}
    for name in (B5, B25, M5):
        mean = {h: v[name][0] for h, v in lpips.items()}
        se = {h: v[name][1] for h, v in lpips.items()}
        rows[name] = {"lpips": mean, "lpips_se": se}
        if nav:
            for mode in ("open", "closed"):
                sr, lo, hi, ms = nav[mode][name]
                rows[name][mode] = {"sr": sr, "ci": [lo, hi], "ms_per_plan": ms}
    return rows


# ---------------------------------------------------------------------------- the LPIPS rule
BETTER = [  # (mwm, baseline, se, verdict)
    (0.25, 0.5, 0.1, "holds"),  # 0.25 below by more than 2·SE = 0.2
    (0.25, 0.5, 0.125, "inconclusive"),  # exactly 2·SE below: not "more than"
    (0.25 - EPS, 0.5, 0.125, "holds"),  # just beyond the boundary
    (0.5, 0.25, 0.125, "inconclusive"),  # exactly 2·SE above
    (0.5 + EPS, 0.25, 0.125, "does not hold"),
    (0.625, 0.25, 0.125, "does not hold"),
    (0.375, 0.375, 0.0, "inconclusive"),  # equal means, no error
    (0.375, 0.5, 0.25, "inconclusive"),  # inside the band
]
NO_WORSE = [
    (0.75, 0.5, 0.125, "holds"),  # exactly 2·SE worse still counts as no worse
    (0.75 + EPS, 0.5, 0.125, "does not hold"),
    (0.25, 0.5, 0.0, "holds"),  # better is no worse
    (0.5, 0.5, 0.0, "holds"),
    (1.0, 0.5, 0.125, "does not hold"),
]


@pytest.mark.parametrize("mwm,base,se,want", BETTER)
def test_verdict_better(mwm, base, se, want):
    assert demo._verdict(mwm, base, se, "better") == want


@pytest.mark.parametrize("mwm,base,se,want", NO_WORSE)
def test_verdict_no_worse(mwm, base, se, want):
    assert demo._verdict(mwm, base, se, "no worse") == want


def test_lpips_claims_use_the_right_baseline_and_the_combined_se():
    """'better' compares MWM with Stage I at 5 steps, 'no worse' with Stage I at 25 steps; the SE
    is hypot(0.03, 0.04) = 0.05, so the band is ±0.1."""
    lp = {"8s": {M5: (0.25, 0.03), B5: (0.375, 0.04), B25: (0.125, 0.04)},  # 0.125 below B5; 0.125 above B25
          "16s": {M5: (0.25, 0.03), B5: (0.3125, 0.04), B25: (0.1875, 0.04)}}  # 0.0625 below; 0.0625 above
    out = demo.claims(_rows(lp))
    assert len(out) == 4  # two horizons x two claims; no navigation rows, no speed / SR claims
    better8, better16 = _find(out, "improves", "8-step"), _find(out, "improves", "16-step")
    worse8, worse16 = _find(out, "at least as good", "8 steps"), _find(out, "at least as good", "16 steps")
    assert (better8["verdict"], better16["verdict"]) == ("holds", "inconclusive")
    assert (worse8["verdict"], worse16["verdict"]) == ("does not hold", "holds")
    assert (better8["baseline"], worse8["baseline"]) == (0.375, 0.125) and better8["mwm"] == 0.25
    for c in out:
        assert c["se"] == pytest.approx(0.05, rel=1e-12)


def test_lpips_claims_only_for_the_far_horizons_present():
    lp = {"1s": {M5: (0.0, 0.01), B5: (1.0, 0.01), B25: (1.0, 0.01)},
          "16s": {M5: (0.25, 0.0), B5: (0.5, 0.0), B25: (0.5, 0.0)}}
    out = demo.claims(_rows(lp))
    assert len(out) == 2 and all("16" in c["claim"] for c in out)
    assert [c["verdict"] for c in out] == ["holds", "holds"]


# ---------------------------------------------------------------------------- speed and success
def _nav(ms_b25=400.0, ms_m5=100.0, sr_m5=(0.5, 0.25, 0.75), sr_b5=(0.5, 0.25, 0.75)):
    row = lambda sr, ms: {"open": (*sr, ms), "closed": (*sr, ms)}  # noqa: E731
    m, b5, b25 = row(sr_m5, ms_m5), row(sr_b5, 100.0), row((0.5, 0.25, 0.75), ms_b25)
    return {mode: {M5: m[mode], B5: b5[mode], B25: b25[mode]} for mode in ("open", "closed")}


@pytest.mark.parametrize("ms_b25,want", [(400.0, "holds"), (400.0 - EPS, "does not hold"),
                                         (800.0, "holds"), (100.0, "does not hold")])
def test_speed_claim_at_4x(ms_b25, want):
    out = demo.claims(_rows({"8s": {M5: (0.5, 0.0), B5: (0.5, 0.0), B25: (0.5, 0.0)}}, _nav(ms_b25=ms_b25)))
    c = _find(out, "faster")
    assert c["verdict"] == want and c["ratio"] == ms_b25 / 100.0


@pytest.mark.parametrize("sr_m5,sr_b5,want", [
    ((0.75, 0.5, 0.875), (0.25, 0.125, 0.5), "inconclusive"),  # intervals touch at 0.5: overlap
    ((0.75, 0.5, 0.875), (0.25, 0.125, 0.5 - EPS), "holds"),  # disjoint, MWM higher
    ((0.25, 0.125, 0.375), (0.75, 0.5, 0.875), "does not hold"),  # disjoint, MWM lower
    ((0.5, 0.25, 0.75), (0.5, 0.25, 0.75), "inconclusive"),  # the same
    ((0.625, 0.25, 0.875), (0.375, 0.125, 0.625), "inconclusive"),  # different SR, overlapping
    ((0.25, 0.125, 0.5), (0.75, 0.5, 0.875), "inconclusive"),  # touching the other way round
    ((0.5, 0.25, 0.625), (0.75, 0.5, 0.875), "inconclusive"),  # the baseline's interval reaches above MWM's
    ((0.25, 0.125, 0.5 - EPS), (0.75, 0.5, 0.875), "does not hold"),
])
def test_success_rate_claims_by_wilson_overlap(sr_m5, sr_b5, want):
    out = demo.claims(_rows({"8s": {M5: (0.5, 0.0), B5: (0.5, 0.0), B25: (0.5, 0.0)}}, _nav(sr_m5=sr_m5, sr_b5=sr_b5)))
    for mode in ("open", "closed"):
        c = _find(out, "planning success", f"({mode} loop)")
        assert c["verdict"] == want and (c["mwm"], c["baseline"]) == (sr_m5[0], sr_b5[0])


def test_verdicts_are_reported_as_found_in_the_report():
    lp = {"8s": {M5: (0.25, 0.0), B5: (0.5, 0.0), B25: (0.125, 0.0)}}
    out = demo.claims(_rows(lp, _nav(ms_b25=50.0)))
    res = {"rows": {}, "settings": {"rollout_samples": 1, "plan_samples": 1, "nav_episodes": 1, "seed": 0,
                                    "success_radius": 0.5, "replan_every": 1},
           "cem": {"num_samples": 1, "repeats": 1, "iterations": 1, "topk": 1, "len_traj": 8},
           "mode": "test", "world_seed": 0, "seconds": 1.0, "device": "cpu", "claims": out, "figures": [],
           "models": "-"}
    text = demo.report_markdown(res)
    for claim, verdict in _verdicts(out).items():
        assert f"**{verdict}**: {claim}" in text


def test_the_claims_as_worded():
    """The report's (and README's) sentences, in order: for each far horizon the two LPIPS
    claims, then speed and the open- and closed-loop success claims."""
    lp = {h: {M5: (0.25, 0.0), B5: (0.5, 0.0), B25: (0.125, 0.0)} for h in ("8s", "16s")}
    assert [c["claim"] for c in demo.claims(_rows(lp, _nav()))] == [
        "post-training improves 8-step rollout LPIPS at 5 DDIM steps",
        "5-step MWM is at least as good as the 25-step baseline at 8 steps (LPIPS)",
        "post-training improves 16-step rollout LPIPS at 5 DDIM steps",
        "5-step MWM is at least as good as the 25-step baseline at 16 steps (LPIPS)",
        "5-step MWM plans at least 4x faster than the 25-step baseline",
        "planning success follows (open loop): MWM SR above Stage I DDIM 5 SR",
        "planning success follows (closed loop): MWM SR above Stage I DDIM 5 SR",
    ]
