"""The demo's report.md: the rows' table (rollout quality, navigation, planning), the claims
with their intervals, the ablations and the figures, from a run's metrics.json contents."""

from __future__ import annotations

import math


def _fmt(v, nd=3):
    return "—" if v is None or (isinstance(v, float) and not math.isfinite(v)) else f"{v:.{nd}f}"


def report_markdown(res: dict) -> str:
    rows = res["rows"]
    hs = [f"{h}s" for h in res["settings"]["horizons"]]
    head = (["model (sampler)"] + [f"LPIPS@{h[:-1]}" for h in hs] + [f"PSNR@{h[:-1]}" for h in hs]
            + ["loop", "SR [95% CI]", "NE (m)", "coll./ep", "ATE", "RPE", "ms per plan (planning eval)"])
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for name, r in rows.items():
        quality = [_fmt(r["lpips"].get(h)) for h in hs] + [_fmt(r["psnr"].get(h), 2) for h in hs]
        if "open" not in r:  # a baseline (rollouts only), or a row planned but not navigated
            plan = [_fmt(r["ate"]), _fmt(r["rpe"]), f"{r['ms_per_plan']:.0f}"] if "ate" in r else ["—"] * 3
            lines.append("| " + " | ".join([name] + quality + ["—"] * 4 + plan) + " |")
            continue
        for mode in ("open", "closed"):
            m = r[mode]
            first = mode == "open"
            lines.append("| " + " | ".join([name if first else ""] + (quality if first else [""] * len(quality)) + [
                mode, f"{m['sr']:.2f} [{m['ci'][0]:.2f}, {m['ci'][1]:.2f}]", _fmt(m["ne"]), _fmt(m["collisions"], 2),
                _fmt(r["ate"]) if first else "", _fmt(r["rpe"]) if first else "",
                f"{r['ms_per_plan']:.0f}" if first else ""]) + " |")
    st, cem = res["settings"], res["cem"]
    text = [f"# mwm demo — {res['mode']}\n",
            f"Built-in world (seed {res['world_seed']}), held-out episodes: rollouts on {st['rollout_samples']} "
            f"test trajectories (operator seeds disjoint from training), planning on {st['plan_samples']} test "
            f"samples, navigation on {st['nav_episodes']} episodes (seed {st['seed'] + 1}); CEM {cem['num_samples']} "
            f"samples × {cem['repeats']} repeat(s), {cem['iterations']} iteration(s), top-{cem['topk']}, "
            f"{cem['len_traj']} steps, "
            f"scored by −LPIPS (pretrained AlexNet) to the goal image; success within {st['success_radius']} m; "
            f"closed loop replans every {st['replan_every']} steps. LPIPS and PSNR at t seconds of NWM's 1-fps "
            f"rollout (one model step per second, 4 frames at 4 Hz). Total time {res['seconds']:.0f} s on {res['device']}.\n",
            "\n".join(lines), "\n\n## The paper's claims, as measured here\n",
            "Each claim compares two rows on the same samples: the mean per-sample difference (first row "
            "named minus the second) with its paired 95 % t-interval and the number of pairs n. It holds "
            "when the interval excludes zero (or the margin) in its favour, does not hold when it excludes "
            "it against it, and is inconclusive otherwise; navigation success is decided by an exact McNemar "
            "test on the discordant episodes (p < 0.05), speed by the paired interval of the per-call time "
            "ratio. The verdict after the arrow is Holm's, over the whole family of claims (family-wise "
            "level 5 %).\n"]
    for c in res["claims"]:
        if "ratio" in c:
            ci = c["ratio_ci95"]
            detail = (f"{c['fast_ms']:.4g} vs {c['slow_ms']:.4g} ms per call, ×{c['ratio']:.2f}"
                      + (f" [{ci[0]:.2f}, {ci[1]:.2f}]" if ci else f" ({c.get('reason', '')})") + f", n = {c['n']} calls")
        elif c["test"] == "McNemar exact":
            detail = f"difference {c['diff']:+.4f}, {c['a_only']} vs {c['b_only']} discordant episodes of {c['n']}"
        else:
            detail = f"difference {c['diff']:+.4f} [{c['ci95'][0]:+.4f}, {c['ci95'][1]:+.4f}], n = {c['n']}"
        p = "" if c["p"] is None else f", p = {c['p']:.2g}, Holm p = {c['p_holm']:.2g}"
        text.append(f"- **{c['verdict']}** → **{c['verdict_holm']}**: {c['claim']} — {detail}{p}")
    if res.get("ablations"):
        text.append("\n## Ablations (rollout LPIPS, DDIM 5, same held-out trajectories)\n")
        text.append("Each variant is post-trained with several seeds (one `mwm sweep`); a cell is the mean over "
                    "seeds [95 % t-interval over seeds]. Variants equal to the base ACC config share its runs.\n")
        text += _ablation_table(res["ablations"], hs)
    if res.get("paradigm"):
        pa = res["paradigm"]
        text.append(f"\n## Training paradigm on a second world (world seed {pa['world_seed']}, its own held-out "
                    "trajectories; rollout LPIPS, DDIM 5)\n")
        text.append(f"The Stage I model adapted to a world it was not trained on, {pa['updates']} updates per variant "
                    "(fine-tuning + ACC: half each); cells as above.\n")
        text += _ablation_table(pa["rows"], hs, seconds=True)
    if res.get("ablation_seconds") is not None:
        text.append(f"\nThe ablations took {res['ablation_seconds'] / 60:.1f} min.\n")
    text.append("\n## Figures\n")
    for f in res["figures"]:
        caption = res.get("captions", {}).get(f, f)
        text.append(f"![{caption}]({f})\n\n*{caption}*\n")
    text.append(f"\nModels: {res['models']}.\n")
    reused = {n: t for n, t in res.get("evaluated", {}).items() if t < res["started"]}
    if reused:  # ISO times in UTC compare as strings
        text.append("Rows reused from an earlier run into this folder (the same settings and weights; their timings "
                    "are that run's): " + "; ".join(f"{n} (evaluated {t})" for n, t in reused.items()) + ".\n")
    return "\n".join(text) + "\n"


def _ablation_table(rows: dict, hs: list[str], seconds: bool = False) -> list[str]:
    """Markdown rows of an ablation table: variant, seeds, LPIPS [interval over seeds] per horizon
    (and the training seconds with `seconds`)."""
    head = "| variant | seeds | " + ("training s | " if seconds else "")
    lines = [head + " | ".join(f"LPIPS@{h[:-1]}" for h in hs) + " |", "|---|---|" + "---|" * (len(hs) + seconds)]
    for name, a in rows.items():
        cell = lambda h, a=a: _fmt(a["lpips"].get(h)) + (  # noqa: E731
            f" [{_fmt(a['ci95'][h][0])}, {_fmt(a['ci95'][h][1])}]" if a["ci95"] and h in a["ci95"] else "")
        extra = f"{a['train_s']:.0f} | " if seconds else ""
        lines.append(f"| {name} | {a['seeds']} | {extra}" + " | ".join(cell(h) for h in hs) + " |")
    return lines


# the figures of each row the report shows, and what each shows
FIGURES = {"rollout_*.png": "the first held-out rollouts, truth / model / copy-last-frame rows with each tile's LPIPS",
           "nav_map_0.png": "navigation episode 1 from above, open and closed loop, with the outcome",
           "nav_candidates_0.png": "CEM candidates of navigation episode 1's first plan, with their scores",
           "plan_candidates_0.png": "CEM candidates of the first planning-evaluation episode, with their scores"}
