"""Recomputes the metrics of `gatelight eval --predictions-out FILE` independently (numpy
only), as docs/STUDY.md and docs/MODEL.md define them, and prints them as JSON with the keys
of `gatelight eval --json`.

argv: predictions.jsonl [rows cols width height]
"""
import json
import sys
from collections import defaultdict

import numpy as np


def average_precision(conf, tp, positives):
    if positives == 0:
        return 0.0
    order = np.argsort(-conf, kind="stable")
    conf, tp = conf[order], tp[order]
    ap, last_recall = 0.0, 0.0
    # One threshold per distinct confidence: the last index of each run of equal values.
    ends = np.flatnonzero(np.append(conf[1:] != conf[:-1], True))
    ctp = np.cumsum(tp)
    for e in ends:
        n_tp = ctp[e]
        recall = n_tp / positives
        precision = n_tp / (e + 1)
        ap += (recall - last_recall) * precision
        last_recall = recall
    return float(ap)


def metrics(outputs, labels, cw, ch):
    o = outputs.reshape(-1, 5).astype(np.float64)
    l = labels.reshape(-1, 5).astype(np.float64)
    gate = l[:, 0] > 0.5
    du = np.abs(o[:, 1] - l[:, 1])
    dv = np.abs(o[:, 2] - l[:, 2])
    dd = np.abs(o[:, 3] - l[:, 3])
    dt = np.abs(o[:, 4] - l[:, 4])
    g = max(int(gate.sum()), 1)
    c = max(len(o), 1)
    centre_ok = gate & (np.hypot(du * cw, dv * ch) <= min(cw, ch) / 2)
    conf = o[:, 0].astype(np.float32)
    return {
        "samples": int(outputs.shape[0]),
        "gates": int(gate.sum()),
        "E_c_px": float((du * cw + dv * ch)[gate].sum() / g),
        "E_d_m": float(dd[gate].sum() / g),
        "E_theta_rad": float(dt[gate].sum() / g),
        "E_c_cells": float((du + dv)[gate].sum() / c),
        "E_d_cells": float(dd[gate].sum() / c),
        "E_theta_cells": float(dt[gate].sum() / c),
        "AP": average_precision(conf, gate.astype(np.int64), int(gate.sum())),
        "AP_centre": average_precision(conf, centre_ok.astype(np.int64), int(gate.sum())),
    }


def main():
    path = sys.argv[1]
    rows, cols, width, height = (int(v) for v in sys.argv[2:6]) if len(sys.argv) > 5 else (3, 4, 160, 120)
    cw, ch = width / cols, height / rows
    records = [json.loads(line) for line in open(path) if line.strip()]
    outputs = np.array([r["output"] for r in records], dtype=np.float32)
    labels = np.array([r["label"] for r in records], dtype=np.float32)
    report = metrics(outputs, labels, cw, ch)
    by_level = defaultdict(list)
    for i, r in enumerate(records):
        by_level[r["light_percent"]].append(i)
    report["per_level"] = {
        f"{level:g}": metrics(outputs[idx], labels[idx], cw, ch) for level, idx in by_level.items()
    }
    print(json.dumps(report))


main()
