"""The paper's claims, decided on a demo run's per-sample numbers: every comparison paired (both
rows scored on the same samples with the same noise), a claim holding only when the 95 %
t-interval of the mean per-sample difference excludes zero in its favour (`decide`)."""

from __future__ import annotations

from mwmjax import stats
from mwmjax.errors import MWMError

# "no worse" is a non-inferiority claim: it holds when the whole 95 % interval of MWM − baseline
# lies below this LPIPS margin (about a tenth of the copy-last-frame error at 1 s in the built-in world).
NONINFERIORITY_MARGIN = 0.01
COPY = "Copy last frame"
MEAN = "Mean frame"
B5, B25, M5 = "Stage I · DDIM 5", "Stage I · DDIM 25", "MWM · DDIM 5"


def decide(a, b, *, lower_is_better: bool = True, kind: str = "better", margin: float = 0.0) -> dict:
    """The verdict on "a beats b" (kind "better") or "a is no worse than b" (kind "no worse",
    lower is better, within `margin`) from the paired per-sample values a, b (n,).
    Returns {"verdict", "diff": mean(a − b), "ci95": [lo, hi], "n"}."""
    d = stats.paired_ci(a, b)
    if kind == "better":
        v = stats.verdict(d, lower_is_better)
    elif kind == "no worse":
        lo, hi = d["ci95"]
        v = "holds" if hi < margin else ("does not hold" if lo > margin else "inconclusive")
    else:
        raise MWMError(f"claim kind must be 'better' or 'no worse', got {kind!r}")
    return {"verdict": v, "diff": d["diff"], "ci95": d["ci95"], "n": d["n"]}


def claims(rows: dict) -> list[dict]:
    """The paper's claims, decided on this run's per-sample numbers (no tuning, reported as found).

    Every comparison is paired: both rows were scored on the same held-out samples (rollouts) or
    episodes (navigation) with the same noise, and a claim holds only when the 95 % t-interval of
    the mean per-sample difference excludes zero in its favour (`decide`)."""
    out = []

    def add(text, a, b, **kw):
        out.append({"claim": text, **decide(a, b, **kw)})

    hs = [h for h in ("1s", "4s") if h in rows[B25]["lpips_values"]]
    for name in (B25, M5):
        for h in hs:
            add(f"{name} predicts better than copying the last frame at {h[:-1]} s (LPIPS)",
                rows[name]["lpips_values"][h], rows[COPY]["lpips_values"][h])
            add(f"{name} predicts better than copying the last frame at {h[:-1]} s (PSNR)",
                rows[name]["psnr_values"][h], rows[COPY]["psnr_values"][h], lower_is_better=False)
    # the few-step gap and what post-training does to it, where rollouts compound (after 1 s)
    far = sorted((h for h in rows[M5]["lpips_values"] if float(h[:-1]) > 1
                  and all(h in rows[n]["lpips_values"] for n in (B5, B25))), key=lambda h: float(h[:-1]))
    for h in far:
        add(f"the few-step gap: Stage I is better with 25 DDIM steps than with 5 at {h[:-1]} s (LPIPS)",
            rows[B25]["lpips_values"][h], rows[B5]["lpips_values"][h])
        add(f"post-training improves {h[:-1]}-s rollout LPIPS at 5 DDIM steps",
            rows[M5]["lpips_values"][h], rows[B5]["lpips_values"][h])
        add(f"5-step MWM is at least as good as the 25-step baseline at {h[:-1]} s "
            f"(LPIPS, margin {NONINFERIORITY_MARGIN})",
            rows[M5]["lpips_values"][h], rows[B25]["lpips_values"][h], kind="no worse", margin=NONINFERIORITY_MARGIN)
    if "ms_per_plan" in rows[M5] and "ms_per_plan" in rows[B25]:
        ratio = rows[B25]["ms_per_plan"] / rows[M5]["ms_per_plan"]
        out.append({"claim": "5-step MWM plans at least 4x faster than the 25-step baseline",
                    "verdict": "holds" if ratio >= 4.0 else "does not hold",
                    "mwm": rows[M5]["ms_per_plan"], "baseline": rows[B25]["ms_per_plan"], "ratio": ratio})
    if "open" in rows[M5] and "open" in rows[B5]:
        for mode in ("open", "closed"):
            add(f"planning success follows ({mode} loop): MWM succeeds more often than Stage I DDIM 5",
                rows[M5][mode]["success_values"], rows[B5][mode]["success_values"], lower_is_better=False)
    return out
