#!/usr/bin/env python3
"""The blind first-frame baseline for the keypose head (docs/recipe.md, recipe 14).

At an episode's first frame every scene of a task starts from the same state, so only the
cameras can say where the object is. A predictor that cannot see does best with the task's
average first-frame keypose (sampler::loader::next_keyposes at t = 0: where each arm next
grasps or releases, as the offset from the hand). This fits that average on the training
scenes and scores it on held-out ones: RMS per coordinate in cm, per arm, the figure that
`openloop` prints for a policy's head as "first frames".

    python3 docs/tools/keypose_first_frame.py data/small_easy/sim HELD_OUT_DIR

Both directories hold the sim's Easy G1-gripper files (sim_TASK_easy_g1_gripper.mcap); needs
numpy and the mcap package.
"""
import json, re, sys
import numpy as np
from mcap.reader import make_reader


def first_frame_labels(path):
    eps = {}
    for _, ch, m in make_reader(open(path, "rb")).iter_messages():
        mm = re.match(r"/joyra/(.*)/(state|action)$", ch.topic)
        if mm:
            ep, kind = mm.groups()
            eps.setdefault(ep, {"state": [], "action": []})[kind].append(json.loads(m.data)["values"])
    out = []
    for e in eps.values():
        a, s = np.array(e["action"]), np.array(e["state"])
        lab = []
        for xyz, g in ((slice(0, 3), 12), (slice(6, 9), 13)):
            ev = next((k for k in range(1, len(a)) if abs(a[k, g] - a[k - 1, g]) > 0.5), len(a) - 1)
            lab.extend((a[ev, xyz] - s[0, xyz]) * 100)
        out.append(lab)
    return np.array(out)


if len(sys.argv) != 3:
    sys.exit("usage: keypose_first_frame.py TRAIN_DIR HELD_OUT_DIR")
for task in ["mouse", "headphones", "cup", "croissant", "food_scraps", "remedy"]:
    f = f"sim_{task}_easy_g1_gripper.mcap"
    train, test = first_frame_labels(f"{sys.argv[1]}/{f}"), first_frame_labels(f"{sys.argv[2]}/{f}")
    e = test - train.mean(0)
    print(f"{task:12s} blind first frame, RMS per coordinate (cm): left {np.sqrt((e[:, :3] ** 2).mean()):.2f}, right {np.sqrt((e[:, 3:] ** 2).mean()):.2f}")
