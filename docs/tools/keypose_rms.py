#!/usr/bin/env python3
"""The keypose head's error over training (docs/recipe.md, recipes 13 and 14).

A run's metrics.jsonl logs the flow loss and the total; with the head on, total - flow is its
masked MSE times keypose_weight, in (10 cm)^2 per coordinate. Prints, per 250-step window, the
median RMS per coordinate in cm and the median flow loss, as `step:rms/flow`.

    python3 docs/tools/keypose_rms.py runs/r15-a 0.5 [runs/r15-b 2 ...]
"""
import json, sys
import numpy as np

args = sys.argv[1:]
if not args or len(args) % 2:
    sys.exit("usage: keypose_rms.py RUN_DIR WEIGHT [RUN_DIR WEIGHT ...]")
for run, w in zip(args[::2], args[1::2]):
    w = float(w)
    rows = [json.loads(l) for l in open(f"{run}/metrics.jsonl")]
    rows = [r for r in rows if "step" in r and "losses" in r and "flow" in r["losses"]]
    out = []
    for a in range(0, rows[-1]["step"] + 1 if rows else 0, 250):
        win = [r for r in rows if a <= r["step"] < a + 250]
        if not win:
            break
        k = np.median([10 * np.sqrt(max(r["losses"]["total"] - r["losses"]["flow"], 0) / w) for r in win])
        f = np.median([r["losses"]["flow"] for r in win])
        out.append(f"{a}:{k:.2f}/{f:.3f}")
    print(run, " ".join(out))
