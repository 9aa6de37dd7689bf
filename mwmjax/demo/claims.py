"""The paper's claims, decided on a demo run's per-sample numbers, as one family.

Every comparison is paired: both rows were scored on the same held-out samples (rollouts),
planning episodes or navigation episodes with the same noise. A continuous claim is decided by
the paired 95 % t-interval of the mean per-sample difference (`decide`): it holds when the
interval excludes zero (or the margin) in its favour, does not hold when it excludes it against
it, and is inconclusive otherwise. A 0/1 claim (navigation success) is decided by an exact
McNemar test on the discordant episodes (`decide_outcomes`). Every claim with a p-value is then
corrected for the family with Holm's method (`with_holm`): `verdict_holm` is the verdict at a
family-wise level of 5 %, reported beside the raw `verdict`.

The few-step claims come for each step count K of the run (5, the paper's, and 2): the gap
(Stage I DDIM 25 better than Stage I DDIM K), its closure (MWM-K better than Stage I DDIM K) and
the headline (MWM-K no worse than Stage I DDIM 25 within a margin, and better), at every horizon.
"""

from __future__ import annotations

import numpy as np

from mwmjax import stats
from mwmjax.errors import MWMError

ALPHA = 0.05  # the family-wise level of the Holm verdicts (the raw verdicts are 95 % intervals)
# "no worse" is a non-inferiority claim: it holds when the whole 95 % interval of MWM − baseline
# lies below this LPIPS margin, fixed before any result: about a thirtieth of the copy-last-frame
# LPIPS at 1 s in the built-in world (0.27–0.29).
NONINFERIORITY_MARGIN = 0.01
# the speed claim: K-step MWM plans at least this fraction of the 25/K speed-up faster (×4 at K = 5)
SPEEDUP_FRACTION = 0.8
COPY = "Copy last frame"
MEAN = "Mean frame"
B25 = "Stage I · DDIM 25"


def mwm_model(k: int) -> str:
    """The name of the MWM model post-trained for K-step inference ("MWM" at the paper's 5)."""
    return "MWM" if k == 5 else f"MWM · {k} steps"


def stage1_row(k: int) -> str:
    return f"Stage I · DDIM {k}"


def mwm_row(k: int) -> str:
    return f"{mwm_model(k)} · DDIM {k}"


B5, M5 = stage1_row(5), mwm_row(5)


def _side(diff: float, lower_is_better: bool, at: float = 0.0) -> int:
    """+1 where the mean difference favours the claim, −1 where it goes against it, 0 at `at`."""
    s = float(np.sign(diff - at))
    return int(-s if lower_is_better else s)


def decide(a, b, *, lower_is_better: bool = True, kind: str = "better", margin: float = 0.0) -> dict:
    """The verdict on "a beats b" (kind "better") or "a is no worse than b" (kind "no worse",
    lower is better, within `margin`) from the paired per-sample values a, b (n,).
    Returns {"verdict", "diff": mean(a − b), "ci95": [lo, hi], "n", "p", "side", "test"}: p is the
    two-sided paired-t p-value of mean(a − b) = 0 ("better") or = margin ("no worse"), and side
    +1 / −1 whether the mean difference lies on the claim's side of 0 (or the margin)."""
    d = stats.paired_ci(a, b)
    if kind == "better":
        v, p, side = stats.verdict(d, lower_is_better), stats.t_test_p(d), _side(d["diff"], lower_is_better)
    elif kind == "no worse":
        lo, hi = d["ci95"]
        v = "holds" if hi < margin else ("does not hold" if lo > margin else "inconclusive")
        shifted = stats.paired_ci(np.asarray(a, np.float64) - margin, b)
        p, side = stats.t_test_p(shifted), _side(d["diff"], True, margin)
    else:
        raise MWMError(f"claim kind must be 'better' or 'no worse', got {kind!r}")
    return {"verdict": v, "diff": d["diff"], "ci95": d["ci95"], "n": d["n"], "p": p, "side": side, "test": "paired t"}


def decide_outcomes(a, b) -> dict:
    """The verdict on "a succeeds more often than b" from paired 0/1 outcomes a, b (n,): an exact
    two-sided McNemar test (mwmjax.stats.mcnemar) at level ALPHA, in the direction of the
    discordant pairs. Returns {"verdict", "diff", "n", "p", "a_only", "b_only", "side", "test"}."""
    m = stats.mcnemar(a, b)
    side = int(np.sign(m["a_only"] - m["b_only"]))
    v = "inconclusive" if m["p"] >= ALPHA or side == 0 else ("holds" if side > 0 else "does not hold")
    return {"verdict": v, "diff": m["diff"], "n": m["n"], "p": m["p"], "a_only": m["a_only"], "b_only": m["b_only"],
            "side": side, "test": "McNemar exact"}


def decide_speedup(fast_ms, slow_ms, at_least: float) -> dict:
    """The verdict on "the fast row plans at least `at_least` times faster" from per-call times
    (ms) of the same planning batches, paired by call: the 95 % t-interval of the mean log
    ratio, exponentiated. With fewer than 2 calls a row has no interval: inconclusive, no p.
    Returns {"verdict", "ratio", "ratio_ci95", "n", "p", "side", "test", "fast_ms", "slow_ms"}."""
    fast, slow = np.asarray(fast_ms, np.float64), np.asarray(slow_ms, np.float64)
    if fast.shape != slow.shape:
        raise MWMError(f"a speed claim pairs the rows' plan calls: {fast.size} calls against {slow.size}")
    out = {"fast_ms": float(np.mean(fast)), "slow_ms": float(np.mean(slow)), "n": int(fast.size),
           "ratio": float(np.exp(np.mean(np.log(slow) - np.log(fast)))), "test": "paired t on log ms"}
    if fast.size < 2:
        return {**out, "verdict": "inconclusive", "ratio_ci95": None, "p": None,
                "side": _side(out["ratio"], False, at_least), "reason": "one timed call per row"}
    d = stats.paired_ci(np.log(slow) - np.log(at_least), np.log(fast))
    lo, hi = (float(np.exp(x) * at_least) for x in d["ci95"])
    v = "holds" if lo > at_least else ("does not hold" if hi < at_least else "inconclusive")
    return {**out, "verdict": v, "ratio_ci95": [lo, hi], "p": stats.t_test_p(d), "side": _side(out["ratio"], False, at_least)}


def with_holm(family: list[dict]) -> list[dict]:
    """The claims with Holm's correction over those with a p-value: `p_holm` and `verdict_holm`
    (holds / does not hold where the adjusted p is below ALPHA, by the side the data lie on;
    inconclusive otherwise, and for a claim without a p-value)."""
    tested = [i for i, c in enumerate(family) if c.get("p") is not None]
    adjusted = dict(zip(tested, stats.holm([family[i]["p"] for i in tested])))
    out = []
    for i, c in enumerate(family):
        p = adjusted.get(i)
        v = ("inconclusive" if p is None or p >= ALPHA or c["side"] == 0
             else "holds" if c["side"] > 0 else "does not hold")
        out.append({**c, "p_holm": p, "verdict_holm": v})
    return out


def _horizons(rows: dict, *names) -> list[str]:
    """The horizons ("4s") every named row has, in order of time."""
    common = set.intersection(*(set(rows[n]["lpips_values"]) for n in names))
    return sorted(common, key=lambda h: float(h[:-1]))


def few_steps_of(rows: dict) -> list[int]:
    """The step counts K with both a Stage I DDIM K and an MWM-K row, the paper's 5 first."""
    ks = sorted({int(name.rsplit(" ", 1)[-1]) for name in rows if name.startswith("Stage I · DDIM ")} - {25},
                key=lambda k: (k != 5, -k))
    return [k for k in ks if mwm_row(k) in rows]


def claims(rows: dict) -> list[dict]:
    """The paper's claims, decided on this run's per-sample numbers (no tuning, reported as found),
    Holm-corrected as one family (see the module doc)."""
    out = []

    def add(text, decision):
        out.append({"claim": text, **decision})

    ks = few_steps_of(rows)
    for name in [B25] + [mwm_row(k) for k in ks]:
        for h in _horizons(rows, name, COPY):
            add(f"{name} predicts better than copying the last frame at {h[:-1]} s (LPIPS)",
                decide(rows[name]["lpips_values"][h], rows[COPY]["lpips_values"][h]))
            add(f"{name} predicts better than copying the last frame at {h[:-1]} s (PSNR)",
                decide(rows[name]["psnr_values"][h], rows[COPY]["psnr_values"][h], lower_is_better=False))
    for k in ks:
        bk, mk = stage1_row(k), mwm_row(k)
        for h in _horizons(rows, B25, bk, mk):
            add(f"the few-step gap: Stage I is better with 25 DDIM steps than with {k} at {h[:-1]} s (LPIPS)",
                decide(rows[B25]["lpips_values"][h], rows[bk]["lpips_values"][h]))
            add(f"post-training improves {h[:-1]}-s rollout LPIPS at {k} DDIM steps",
                decide(rows[mk]["lpips_values"][h], rows[bk]["lpips_values"][h]))
            add(f"{k}-step MWM is at least as good as the 25-step baseline at {h[:-1]} s "
                f"(LPIPS, margin {NONINFERIORITY_MARGIN})",
                decide(rows[mk]["lpips_values"][h], rows[B25]["lpips_values"][h], kind="no worse",
                       margin=NONINFERIORITY_MARGIN))
            add(f"{k}-step MWM is better than the 25-step baseline at {h[:-1]} s (LPIPS)",
                decide(rows[mk]["lpips_values"][h], rows[B25]["lpips_values"][h]))
    for k in ks:
        bk, mk = stage1_row(k), mwm_row(k)
        if "plan_call_ms" in rows[mk] and "plan_call_ms" in rows[B25]:
            at_least = SPEEDUP_FRACTION * 25 / k
            add(f"{k}-step MWM plans at least {at_least:g}x faster than the 25-step baseline",
                decide_speedup(rows[mk]["plan_call_ms"], rows[B25]["plan_call_ms"], at_least))
        if "ate_values" in rows[mk] and "ate_values" in rows[bk]:
            add(f"{k}-step MWM plans closer to the true path than Stage I DDIM {k} (ATE)",
                decide(rows[mk]["ate_values"], rows[bk]["ate_values"]))
        if "open" in rows[mk] and "open" in rows[bk]:
            for mode in ("open", "closed"):
                add(f"planning success follows ({mode} loop): {k}-step MWM succeeds more often than Stage I DDIM {k}",
                    decide_outcomes(rows[mk][mode]["success_values"], rows[bk][mode]["success_values"]))
                add(f"{k}-step MWM ends closer to the goal than Stage I DDIM {k} ({mode} loop, navigation error)",
                    decide(rows[mk][mode]["ne_values"], rows[bk][mode]["ne_values"]))
    return with_holm(out)
