#!/usr/bin/env python3
"""Blind baselines for the keypose head (docs/recipe.md, recipe 13).

How well can the next keypose (sampler::loader::next_keyposes: where each arm's gripper command
next changes, as the offset from the state, in units of 10 cm) be predicted from the state
alone, without the cameras? Per task and pooled over tasks: the mean, a linear and a quadratic
least-squares fit on the hands' xyz and grippers, fitted on the even episodes of each file and
scored on the odd ones. Prints the RMS error per coordinate in cm, the unit in which the
training metrics give the head's error (sqrt((total - flow) / keypose_weight) * 10).

    python3 docs/tools/keypose_baseline.py data/small_easy/sim

Needs numpy and the mcap package; reads every *.mcap of the directory (a few minutes for the
80-scene set).
"""
import json, glob, re, sys
import numpy as np
from mcap.reader import make_reader
root = sys.argv[1]
res = {}
allE = {'mean': [], 'lin': [], 'quad': []}
PX, PY, PT = [], [], []
for f in sorted(glob.glob(f'{root}/*.mcap')):
    eps = {}
    for sch, ch, m in make_reader(open(f, 'rb')).iter_messages():
        mm = re.match(r'/joyra/(.*)/(state|action)$', ch.topic)
        if not mm: continue
        ep, kind = mm.groups()
        eps.setdefault(ep, {'state': [], 'action': []})[kind].append(json.loads(m.data)['values'])
    X, Y, G = [], [], []
    for gi, (ep, e) in enumerate(eps.items()):
        A = np.array(e['action']); S = np.array(e['state']); n = len(A)
        for t in range(n):
            lab = []
            for xyz, g in ((slice(0, 3), 12), (slice(6, 9), 13)):
                ev = next((k for k in range(t + 1, n) if abs(A[k, g] - A[k - 1, g]) > 0.5), n - 1)
                lab.extend((A[ev, xyz] - S[t, xyz]) / 0.1)
            X.append(np.concatenate([S[t, 0:3], S[t, 6:9], S[t, 12:14]])); Y.append(lab); G.append(gi)
    X, Y, G = np.array(X), np.array(Y), np.array(G)
    # Scene-wise split: fit on even episodes, test on odd ones.
    tr, te = G % 2 == 0, G % 2 == 1
    PX.append(X); PY.append(Y); PT.append(tr)
    def rms(P): return 10 * np.sqrt(np.mean((P - Y[te]) ** 2))
    out = {'mean': rms(np.tile(Y[tr].mean(0), (te.sum(), 1)))}
    for name, F in (('lin', np.c_[X, np.ones(len(X))]),
                    ('quad', np.c_[X, np.ones(len(X)), np.einsum('ni,nj->nij', X, X).reshape(len(X), -1)])):
        W, *_ = np.linalg.lstsq(F[tr], Y[tr], rcond=None)
        out[name] = rms(F[te] @ W)
        allE[name].append(((F[te] @ W - Y[te]) ** 2))
    allE['mean'].append((np.tile(Y[tr].mean(0), (te.sum(), 1)) - Y[te]) ** 2)
    task = f.split('/')[-1].split('_easy')[0].replace('sim_', '')
    print(f"{task:12s} frames {len(X):6d}  RMS per coordinate (cm): task mean {out['mean']:.1f}, linear in state {out['lin']:.1f}, quadratic {out['quad']:.1f}")
for k, v in allE.items():
    print(f"all tasks, {k}: {10*np.sqrt(np.mean(np.concatenate(v))):.1f} cm")

X = np.concatenate(PX); Y = np.concatenate(PY); tr = np.concatenate(PT); te = ~tr
for name, F in (('pooled mean', np.ones((len(X), 1))), ('pooled linear', np.c_[X, np.ones(len(X))]),
                ('pooled quadratic', np.c_[X, np.ones(len(X)), np.einsum('ni,nj->nij', X, X).reshape(len(X), -1)])):
    W, *_ = np.linalg.lstsq(F[tr], Y[tr], rcond=None)
    print(f"all tasks, one fit without the task, {name}: {10*np.sqrt(np.mean((F[te] @ W - Y[te])**2)):.1f} cm")
