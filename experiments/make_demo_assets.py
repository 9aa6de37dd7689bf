"""Package the demo's trained models into `mwmjax/assets/demo/` with a manifest of how they were made.

    mwm train stage1 --config demo_stage1 --out runs/demo/stage1
    mwm train acc    --config demo_acc    --out runs/demo/acc
    mwm train acc    --config demo_acc    --out runs/demo/acc_l2 --set acc.loss=l2
    python experiments/make_demo_assets.py --runs runs/demo

(`mwm demo --retrain` runs the same two trainings itself.)
"""

from __future__ import annotations

import argparse
import hashlib
import json
import shutil
from pathlib import Path

from mwmjax.files import atomic_write
from mwmjax.model import load_model

ASSETS = Path(__file__).resolve().parents[1] / "mwmjax" / "assets" / "demo"


def _sha(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _last(metrics: Path) -> dict:
    rows = [json.loads(x) for x in metrics.read_text().splitlines() if '"loss"' in x]
    return rows[-1] if rows else {}


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--runs", default="runs/demo")
    a = ap.parse_args()
    runs = Path(a.runs)
    s1, acc = runs / "stage1", runs / "acc"
    ASSETS.mkdir(parents=True, exist_ok=True)
    shutil.copyfile(s1 / "model.safetensors", ASSETS / "stage1.safetensors")
    for run, folder in ((acc, "acc_adapter"), (runs / "acc_l2", "acc_l2_adapter")):
        if (ASSETS / folder).exists():
            shutil.rmtree(ASSETS / folder)
        shutil.copytree(run / "adapter", ASSETS / folder)
    wm, extra = load_model(ASSETS / "stage1.safetensors")
    _, acc_extra = load_model(acc / "model.safetensors")
    manifest = {
        "command": "mwm train stage1 --config demo_stage1 --out runs/demo/stage1 && "
                   "mwm train acc --config demo_acc --out runs/demo/acc && "
                   "mwm train acc --config demo_acc --out runs/demo/acc_l2 --set acc.loss=l2",
        "stage1": {"config": extra["config"], "steps": extra["step"], "final_metrics": _last(s1 / "metrics.jsonl"),
                   "data_seed": extra["config"]["data"]["sim"], "sha256": _sha(ASSETS / "stage1.safetensors")},
        "acc": {"config": acc_extra["config"], "steps": acc_extra["step"], "final_metrics": _last(acc / "metrics.jsonl"),
                "sha256": _sha(ASSETS / "acc_adapter" / "adapter_model.safetensors")},
        "acc_l2": {"steps": load_model(runs / "acc_l2" / "model.safetensors")[1]["step"],
                   "final_metrics": _last(runs / "acc_l2" / "metrics.jsonl"),
                   "sha256": _sha(ASSETS / "acc_l2_adapter" / "adapter_model.safetensors")},
        "model": {"cdit": wm.cfg.to_dict(), "tokenizer": wm.tok_cfg.to_dict()},
    }
    with atomic_write(ASSETS / "manifest.json") as tmp:
        Path(tmp).write_text(json.dumps(manifest, indent=1))
    total = sum(p.stat().st_size for p in ASSETS.rglob("*") if p.is_file())
    print(f"wrote {ASSETS} ({total / 2**20:.1f} MiB)")


if __name__ == "__main__":
    main()
