"""Independent checks of gatelight against OpenCV and numpy (used by the test suite).

  crosscheck.py filter OUT_DIR IMAGE...
      For each IMAGE, recompute the pencil filter (docs/MODEL.md) with numpy (BT.601 integer gray), OpenCV
      (dilate with its own 5x5 ellipse, border taps ignored) and numpy's integer
      floor(255*G/D), and compare
      bit for bit with OUT_DIR/<stem>.png written by `gatelight filter`.

  crosscheck.py labels SEQUENCE_DIR [TOLERANCE_PX]
      Re-derive every label of a recorded sequence with cv2.fisheye.projectPoints from the
      recorded poses and gates (own quaternion and frame algebra, docs/DATA.md "Conventions") and
      compare with labels.jsonl.

Prints one JSON object; exits 1 when anything disagrees.
"""
import csv
import json
import math
import os
import sys
import tomllib

import cv2
import numpy as np


def reference_pencil(path):
    bgr = cv2.imread(path, cv2.IMREAD_COLOR)
    if bgr is None:
        raise ValueError(f"{path}: OpenCV cannot read it")
    # The filter's BT.601 integer gray is OpenCV 4's cvtColor; OpenCV 5 moved to
    # 15-bit coefficients (9798, 19235, 3735), which differ by one level on a few pixels.
    b, g, r = (bgr[..., i].astype(np.int64) for i in range(3))
    gray = ((r * 4899 + g * 9617 + b * 1868 + 8192) >> 14).astype(np.uint8)
    kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (5, 5))
    # The default border value of dilate is the minimum: outside taps never win.
    dil = cv2.dilate(gray, kernel)
    g = gray.astype(np.int64)
    d = dil.astype(np.int64)
    out = np.where(d == 0, 0, (255 * g) // np.maximum(d, 1))
    return out.astype(np.uint8)


def check_filter(out_dir, images):
    kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (5, 5))
    expected_kernel = np.array(
        [[0, 0, 1, 0, 0], [1, 1, 1, 1, 1], [1, 1, 1, 1, 1], [1, 1, 1, 1, 1], [0, 0, 1, 0, 0]],
        dtype=np.uint8,
    )
    report = {"kernel_matches": bool((kernel == expected_kernel).all()), "images": []}
    ok = report["kernel_matches"]
    for path in images:
        stem = os.path.splitext(os.path.basename(path))[0]
        ours = cv2.imread(os.path.join(out_dir, stem + ".png"), cv2.IMREAD_UNCHANGED)
        ref = reference_pencil(path)
        entry = {"image": path, "size": [int(ref.shape[1]), int(ref.shape[0])]}
        if ours is None or ours.shape != ref.shape:
            entry["error"] = "missing or wrong size"
            ok = False
        else:
            diff = int((ours != ref).sum())
            entry["differing_pixels"] = diff
            ok = ok and diff == 0
        report["images"].append(entry)
    report["ok"] = ok
    return report


def quat_to_matrix(w, x, y, z):
    n = math.sqrt(w * w + x * x + y * y + z * z)
    w, x, y, z = w / n, x / n, y / n, z / n
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def wrap_half_turn(a):
    a = math.fmod(a, math.pi)
    if a < 0:
        a += math.pi
    return a - math.pi if a > math.pi / 2 else a


def read_gates(path):
    with open(path) as f:
        rows = list(csv.DictReader(f))
    sets = {}
    for r in rows:
        t = int(float(r.get("t_ns", 0)))
        sets.setdefault(t, []).append(
            (int(r["id"]), np.array([float(r["x"]), float(r["y"]), float(r["z"])]), float(r["yaw"]))
        )
    return sorted(sets.items())


def gates_at(sets, t):
    current = sets[0][1]
    for start, gates in sets:
        if start <= t:
            current = gates
    return current


def check_labels(seq_dir, tol):
    with open(os.path.join(seq_dir, "sequence.toml"), "rb") as f:
        meta = tomllib.load(f)
    cam = meta["camera"]
    K = np.array([[cam["fx"], 0, cam["cx"]], [0, cam["fy"], cam["cy"]], [0, 0, 1]], dtype=np.float64)
    D = np.array(cam["k"], dtype=np.float64).reshape(4, 1)
    W, H = cam["width"], cam["height"]
    R_bc = quat_to_matrix(*meta["extrinsics"]["rotation_wxyz"])
    t_bc = np.array(meta["extrinsics"]["translation"])
    max_range = meta.get("label", {}).get("max_range_m", 10.0)
    min_range = meta.get("label", {}).get("min_range_m", 0.5)
    gate_sets = read_gates(os.path.join(seq_dir, "gates.csv"))
    labels = {}
    with open(os.path.join(seq_dir, "labels.jsonl")) as f:
        for line in f:
            if line.strip():
                obj = json.loads(line)
                labels[obj["frame"]] = {g["id"]: g for g in obj["gates"]}
    worst_px = 0.0
    worst_dist = 0.0
    worst_orient = 0.0
    mismatched = []
    n_gates = 0
    with open(os.path.join(seq_dir, "poses.csv")) as f:
        poses = list(csv.DictReader(f))
    for frame, p in enumerate(poses):
        R_wb = quat_to_matrix(float(p["qw"]), float(p["qx"]), float(p["qy"]), float(p["qz"]))
        t_wb = np.array([float(p["x"]), float(p["y"]), float(p["z"])])
        R_wc = R_wb @ R_bc
        t_wc = R_wb @ t_bc + t_wb
        R_cw = R_wc.T
        t_cw = -R_cw @ t_wc
        rvec, _ = cv2.Rodrigues(R_cw)
        heading = math.atan2(R_wb[1, 0], R_wb[0, 0])
        expected = {}
        for gid, pos, yaw in gates_at(gate_sets, int(p["t_ns"])):
            pc = R_cw @ pos + t_cw
            dist = float(np.linalg.norm(pc))
            if pc[2] <= 0 or dist > max_range or dist < min_range:
                continue
            img, _ = cv2.fisheye.projectPoints(pos.reshape(1, 1, 3), rvec, t_cw.reshape(3, 1), K, D)
            u, v = img[0, 0]
            if 0 <= u < W and 0 <= v < H:
                expected[gid] = (float(u), float(v), dist, wrap_half_turn(yaw - heading))
        got = labels.get(frame, {})
        if set(expected) != set(got):
            mismatched.append(frame)
            continue
        for gid, (u, v, dist, orient) in expected.items():
            g = got[gid]
            n_gates += 1
            worst_px = max(worst_px, abs(g["u"] - u), abs(g["v"] - v))
            worst_dist = max(worst_dist, abs(g["distance"] - dist))
            d_or = abs(g["orientation"] - orient)
            worst_orient = max(worst_orient, min(d_or, abs(d_or - math.pi)))
    ok = not mismatched and worst_px < tol and worst_dist < 1e-6 and worst_orient < 1e-6
    return {
        "frames": len(poses),
        "gates_compared": n_gates,
        "frames_with_other_gates": mismatched[:20],
        "max_centre_error_px": worst_px,
        "max_distance_error_m": worst_dist,
        "max_orientation_error_rad": worst_orient,
        "tolerance_px": tol,
        "opencv_version": cv2.__version__,
        "ok": ok,
    }


def main():
    mode = sys.argv[1]
    if mode == "filter":
        report = check_filter(sys.argv[2], sys.argv[3:])
    elif mode == "labels":
        tol = float(sys.argv[3]) if len(sys.argv) > 3 else 0.01
        report = check_labels(sys.argv[2], tol)
    else:
        raise SystemExit(f"unknown mode {mode}")
    print(json.dumps(report))
    sys.exit(0 if report["ok"] else 1)


main()
