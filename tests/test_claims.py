"""The demo's claim logic on constructed numbers: each decision rule, its boundaries and its
inconclusive case. The rules, as `mwmjax.demo.claims` states them:

- every comparison is paired: d_i = a_i − b_i over the same samples, mean and 95 % t-interval
  (mwmjax.stats.paired_ci);
- "better" holds when the interval lies wholly on a's side of 0 (below for LPIPS, above for
  PSNR and success), does not hold when wholly on the other side, else inconclusive;
- "no worse" (LPIPS, margin δ): holds when the interval's upper end is below δ, does not hold
  when its lower end is above δ, else inconclusive;
- speed: holds when the 25-step baseline's ms per plan is at least 4x MWM's.

Per-sample vectors are built as base + shift + spread·(−1, 0, +1, …) so the interval is known by
hand: mean = shift, half-width = t(0.95, n−1)·sd/√n.
"""

import math

import numpy as np
import pytest

from mwmjax import stats
from mwmjax.demo.claims import B5, B25, COPY, M5, NONINFERIORITY_MARGIN, claims, decide
from mwmjax.demo.report import report_markdown

N = 9  # pairs per comparison
PATTERN = np.array([-1.0, 0.0, 1.0] * 3)  # mean 0, sd (ddof 1) = sqrt(6/8)
HALF = stats.t_quantile(0.95, N - 1) * math.sqrt(6 / 8) / math.sqrt(N)  # the interval's half-width at spread 1


def _vals(level: float, shift: float = 0.0, spread: float = 0.0) -> list[float]:
    return list(level + shift + spread * PATTERN)


def _row(lpips: dict, psnr: dict | None = None, nav: dict | None = None) -> dict:
    r = {"lpips_values": lpips, "psnr_values": psnr or {h: _vals(20.0) for h in lpips}}
    if nav:
        r.update(nav)
    return r


def _rows(lp: dict, psnr: dict | None = None, nav: dict | None = None) -> dict:
    """lp: {row: {horizon: values}}; missing rows get LPIPS 0.5 everywhere."""
    hs = sorted({h for v in lp.values() for h in v}, key=lambda h: float(h[:-1]))
    out = {}
    for name in (COPY, B5, B25, M5):
        values = {h: lp.get(name, {}).get(h, _vals(0.5)) for h in hs}
        out[name] = _row(values, (psnr or {}).get(name), (nav or {}).get(name))
    return out


def _find(claims: list[dict], *words) -> dict:
    hits = [c for c in claims if all(w in c["claim"] for w in words)]
    assert len(hits) == 1, (words, [c["claim"] for c in claims])
    return hits[0]


# ---------------------------------------------------------------------------- decide()
@pytest.mark.parametrize("shift,spread,lower,want", [
    (-0.25, 0.1, True, "holds"),  # interval [−0.25 ± 0.1·HALF] below 0
    (+0.25, 0.1, True, "does not hold"),
    (-0.05, 1.0, True, "inconclusive"),  # contains 0
    (+0.25, 0.1, False, "holds"),  # higher is better: the mirror image
    (-0.25, 0.1, False, "does not hold"),
    (0.0, 0.0, True, "inconclusive"),  # identical samples: no difference
])
def test_decide_better(shift, spread, lower, want):
    d = decide(_vals(0.5, shift, spread), _vals(0.5), lower_is_better=lower)
    assert d["verdict"] == want and d["n"] == N
    assert d["diff"] == pytest.approx(shift, abs=1e-12)
    np.testing.assert_allclose(d["ci95"], [shift - spread * HALF, shift + spread * HALF], atol=1e-12)


def test_decide_boundary_just_inside_and_outside():
    """Upper end of the interval just below / just above 0."""
    spread = 0.1
    for eps, want in ((1e-9, "holds"), (-1e-9, "inconclusive")):
        shift = -(spread * HALF) - eps
        assert decide(_vals(0.5, shift, spread), _vals(0.5))["verdict"] == want


@pytest.mark.parametrize("hi_end,lo_end,want", [
    (0.5, None, "holds"),  # upper end at half the margin
    (1.5, None, "inconclusive"),  # upper end beyond the margin, lower end below it
    (None, 1.5, "does not hold"),  # the whole interval beyond the margin
])
def test_decide_no_worse_against_the_margin(hi_end, lo_end, want):
    m, spread = NONINFERIORITY_MARGIN, NONINFERIORITY_MARGIN
    shift = hi_end * m - spread * HALF if hi_end is not None else lo_end * m + spread * HALF
    d = decide(_vals(0.5, shift, spread), _vals(0.5), kind="no worse", margin=m)
    assert d["verdict"] == want


def test_decide_rejects_an_unknown_kind():
    with pytest.raises(Exception, match="kind"):
        decide(_vals(0.5), _vals(0.5), kind="similar")


# ---------------------------------------------------------------------------- claims()
def test_copy_last_frame_claims_compare_with_the_copy_row_in_both_metrics():
    """Stage I DDIM 25 beats the copy on LPIPS at 1 s but not on PSNR; MWM is worse on LPIPS at 4 s."""
    lp = {COPY: {"1s": _vals(0.3), "4s": _vals(0.4)},
          B25: {"1s": _vals(0.3, -0.1, 0.01), "4s": _vals(0.4, -0.1, 0.01)},
          M5: {"1s": _vals(0.3, -0.1, 0.01), "4s": _vals(0.4, +0.1, 0.01)}}
    psnr = {COPY: {"1s": _vals(16.0), "4s": _vals(15.0)},
            B25: {"1s": _vals(16.0, -1.0, 0.1), "4s": _vals(15.0, +1.0, 0.1)},
            M5: {"1s": _vals(16.0, +1.0, 0.1), "4s": _vals(15.0, +1.0, 0.1)}}
    out = claims(_rows(lp, psnr))
    assert len(out) == 8 + 3  # 2 rows × 2 horizons × 2 metrics, the 3 few-step claims at 4 s; no navigation
    assert _find(out, B25, "copying", "at 1 s", "LPIPS")["verdict"] == "holds"
    assert _find(out, B25, "copying", "at 1 s", "PSNR")["verdict"] == "does not hold"
    assert _find(out, B25, "copying", "at 4 s", "PSNR")["verdict"] == "holds"
    assert _find(out, M5, "copying", "at 4 s", "LPIPS")["verdict"] == "does not hold"
    c = _find(out, M5, "copying", "at 1 s", "PSNR")
    assert c["verdict"] == "holds" and c["diff"] == pytest.approx(1.0) and c["n"] == N


def test_far_horizon_claims_pick_the_right_pairs():
    """The few-step gap is Stage I 25 vs Stage I 5; 'improves' is MWM 5 vs Stage I 5; 'no worse'
    is MWM 5 vs Stage I 25 against the margin."""
    lp = {B5: {"8s": _vals(0.6)}, B25: {"8s": _vals(0.45)}, M5: {"8s": _vals(0.455, 0.0, 0.0001)}}
    out = claims(_rows(lp))
    gap = _find(out, "few-step gap", "at 8 s")
    assert gap["verdict"] == "holds" and gap["diff"] == pytest.approx(-0.15)
    imp = _find(out, "improves", "8-s rollout")
    assert imp["verdict"] == "holds" and imp["diff"] == pytest.approx(-0.145)
    nw = _find(out, "at least as good", "at 8 s")
    assert nw["verdict"] == "holds" and nw["diff"] == pytest.approx(0.005)  # within the 0.01 margin
    lp[M5]["8s"] = _vals(0.5)
    assert _find(claims(_rows(lp)), "at least as good")["verdict"] == "does not hold"


def _nav(ms_b25=400.0, ms_m5=100.0, succ_m5=None, succ_b5=None):
    def mode(succ, ms):
        return {"ms_per_plan": ms, "success_values": list(succ)}
    succ_m5 = [1.0] * N if succ_m5 is None else succ_m5
    succ_b5 = [0.0] * N if succ_b5 is None else succ_b5
    return {M5: {"ms_per_plan": ms_m5, **{m: mode(succ_m5, ms_m5) for m in ("open", "closed")}},
            B5: {"ms_per_plan": 100.0, **{m: mode(succ_b5, 100.0) for m in ("open", "closed")}},
            B25: {"ms_per_plan": ms_b25}}  # planned (for its speed), not navigated


@pytest.mark.parametrize("ms_b25,want", [(400.0, "holds"), (400.0 - 1e-9, "does not hold"), (100.0, "does not hold")])
def test_speed_claim_at_4x(ms_b25, want):
    c = _find(claims(_rows({B25: {"1s": _vals(0.5)}}, nav=_nav(ms_b25=ms_b25))), "faster")
    assert c["verdict"] == want and c["ratio"] == ms_b25 / 100.0


@pytest.mark.parametrize("succ_m5,succ_b5,want", [
    ([1.0] * N, [0.0] * N, "holds"),
    ([0.0] * N, [1.0] * N, "does not hold"),
    ([1, 0, 1, 0, 1, 0, 1, 0, 1], [0, 1, 0, 1, 0, 1, 0, 1, 1], "inconclusive"),  # 5/9 vs 5/9
    ([1, 1, 1, 1, 1, 1, 0, 0, 0], [1, 1, 1, 1, 1, 1, 0, 0, 0], "inconclusive"),  # the same episodes
])
def test_success_claims_are_paired_per_episode(succ_m5, succ_b5, want):
    out = claims(_rows({B25: {"1s": _vals(0.5)}}, nav=_nav(succ_m5=succ_m5, succ_b5=succ_b5)))
    for mode in ("open", "closed"):
        c = _find(out, "planning success", f"({mode} loop)")
        assert c["verdict"] == want and c["n"] == N
        assert c["diff"] == pytest.approx(np.mean(succ_m5) - np.mean(succ_b5))


def test_verdicts_and_intervals_are_reported_as_found():
    out = claims(_rows({B5: {"8s": _vals(0.6)}, B25: {"1s": _vals(0.5), "8s": _vals(0.45)}}, nav=_nav(ms_b25=50.0)))
    res = {"rows": {}, "settings": {"rollout_samples": 1, "plan_samples": 1, "nav_episodes": 1, "seed": 0, "horizons": [1],
                                    "success_radius": 0.5, "replan_every": 1},
           "cem": {"num_samples": 1, "repeats": 1, "iterations": 1, "topk": 1, "len_traj": 8},
           "mode": "test", "world_seed": 0, "seconds": 1.0, "device": "cpu", "claims": out, "figures": [],
           "models": "-"}
    text = report_markdown(res)
    for c in out:
        assert f"**{c['verdict']}**: {c['claim']}" in text
        if "ci95" in c:
            assert f"[{c['ci95'][0]:+.4f}, {c['ci95'][1]:+.4f}], n = {c['n']}" in text


def test_the_claims_as_worded():
    """The report's (and README's) sentences, in order."""
    hs = ("1s", "4s", "8s")
    lp = {name: {h: _vals(0.5) for h in hs} for name in (B5, B25, M5, COPY)}
    got = [c["claim"] for c in claims(_rows(lp, nav=_nav()))]
    assert got == [
        f"{B25} predicts better than copying the last frame at 1 s (LPIPS)",
        f"{B25} predicts better than copying the last frame at 1 s (PSNR)",
        f"{B25} predicts better than copying the last frame at 4 s (LPIPS)",
        f"{B25} predicts better than copying the last frame at 4 s (PSNR)",
        f"{M5} predicts better than copying the last frame at 1 s (LPIPS)",
        f"{M5} predicts better than copying the last frame at 1 s (PSNR)",
        f"{M5} predicts better than copying the last frame at 4 s (LPIPS)",
        f"{M5} predicts better than copying the last frame at 4 s (PSNR)",
        "the few-step gap: Stage I is better with 25 DDIM steps than with 5 at 4 s (LPIPS)",
        "post-training improves 4-s rollout LPIPS at 5 DDIM steps",
        "5-step MWM is at least as good as the 25-step baseline at 4 s (LPIPS, margin 0.01)",
        "the few-step gap: Stage I is better with 25 DDIM steps than with 5 at 8 s (LPIPS)",
        "post-training improves 8-s rollout LPIPS at 5 DDIM steps",
        "5-step MWM is at least as good as the 25-step baseline at 8 s (LPIPS, margin 0.01)",
        "5-step MWM plans at least 4x faster than the 25-step baseline",
        "planning success follows (open loop): MWM succeeds more often than Stage I DDIM 5",
        "planning success follows (closed loop): MWM succeeds more often than Stage I DDIM 5",
    ]


def test_decide_defaults_and_the_margin_itself():
    """"no worse" without a margin means margin 0; an interval that ends exactly at the margin
    decides nothing (constant differences: the interval is the point 0.5)."""
    a, b = [1.0] * N, [0.5] * N
    assert decide(a, b, kind="no worse")["verdict"] == "does not hold"
    assert decide(a, b, kind="no worse", margin=0.75)["verdict"] == "holds"
    assert decide(a, b, kind="no worse", margin=0.5)["verdict"] == "inconclusive"


def test_two_digit_horizons_are_named_whole():
    hs = ("1s", "4s", "16s")
    lp = {name: {h: _vals(0.5) for h in hs} for name in (B5, B25, M5, COPY)}
    got = [c["claim"] for c in claims(_rows(lp))]
    assert got[-3:] == [
        "the few-step gap: Stage I is better with 25 DDIM steps than with 5 at 16 s (LPIPS)",
        "post-training improves 16-s rollout LPIPS at 5 DDIM steps",
        "5-step MWM is at least as good as the 25-step baseline at 16 s (LPIPS, margin 0.01)",
    ]


def test_the_few_step_claims_start_after_one_second_where_every_row_has_the_horizon():
    lp = {name: {h: _vals(0.5) for h in ("1s", "2s")} for name in (B5, B25, M5, COPY)}
    got = [c["claim"] for c in claims(_rows(lp))]
    assert [c for c in got if "copying" not in c] == [
        "the few-step gap: Stage I is better with 25 DDIM steps than with 5 at 2 s (LPIPS)",
        "post-training improves 2-s rollout LPIPS at 5 DDIM steps",
        "5-step MWM is at least as good as the 25-step baseline at 2 s (LPIPS, margin 0.01)",
    ]
    rows = _rows(lp)
    del rows[B5]["lpips_values"]["2s"]  # a horizon one of the compared rows lacks gives no claim
    assert not [c for c in claims(rows) if "few-step" in c["claim"]]


def test_speed_and_success_claims_need_both_rows():
    """A row that was not planned or navigated gives no speed or success claim (not a KeyError)."""
    nav = _nav()
    for drop in (B25, M5):
        partial = {k: ({kk: vv for kk, vv in v.items() if kk != "ms_per_plan"} if k == drop else v) for k, v in nav.items()}
        assert not [c for c in claims(_rows({B25: {"1s": _vals(0.5)}}, nav=partial)) if "faster" in c["claim"]]
    for drop in (B5, M5):
        partial = {k: ({kk: vv for kk, vv in v.items() if kk not in ("open", "closed")} if k == drop else v)
                   for k, v in nav.items()}
        assert not [c for c in claims(_rows({B25: {"1s": _vals(0.5)}}, nav=partial)) if "success" in c["claim"]]
