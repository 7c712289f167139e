#!/usr/bin/env python3
"""Calibrates the vision service's steps after the models from TRAINING/VALIDATION frames only:

- [vision.contact_filter]: onset/release rates from the sensor-contact sequences, the evidence
  `logit_scale·logit + logit_offset` by logistic regression of the true state on the classifier's
  logit (the fitting set's prior log-odds removed), and max_evidence chosen by F1 on the same
  frames (a grid; the filter below is the same arithmetic as runtime/src/vision/contact_filter.rs);
- [vision.position] box_min_m / box_max_m: the mean over demonstrations of the true tip's
  per-demonstration minimum and maximum (what the paper's Eq. 4 normalises by, estimated before
  the demonstration is seen), in the base frame and (box_relative_to_start) as offsets from the
  median of each demonstration's first 5 tips;
- [vision.contact_geometry] free_height_m: the measured tip height above the tissue at true
  contact onsets (the first 5 frames of each contact), 99th percentile + 1 mm: a veto above it
  would delay almost no onset;
- [vision.contact_geometry] height_evidence: the classifier's logit corrected by the measured
  height h (mm), `logit + min(0, sum_k (w_k + v_k*logit) * max(min(h, 20) - above_k, 0))` with the
  hinges at 2, 4 and 8 mm: (w, v) by logistic regression of the true state with the classifier's
  logit as a fixed offset (so a frame at or below 2 mm keeps the classifier's probability), the
  same arithmetic as runtime/src/vision/height_evidence.rs.

Input: vision_frames.csv written by
  haptics eval --suite S --contact vision --split validation --report DIR
(with the contact filter disabled, so p_raw is the classifier's own output).
Usage: python3 models/calibrate_vision.py DIR/vision_frames.csv --out models/results/vision_calibration_S.json
Needs numpy only.
"""
import argparse
import json
import math

import numpy as np

P_FLOOR = 1e-6
# The runtime's session start: the median of the first 5 tips ([vision.position] session_median_frames).
START_FRAMES = 5
# A contact onset's frames: the first 5 of each true contact.
ONSET_FRAMES = 5
HEIGHT_MARGIN_M = 0.001
# The height-evidence hinges (mm above the tissue) and the height they stop growing at
# (runtime/src/vision/height_evidence.rs: HEIGHT_CAP_MM).
HEIGHT_HINGES_MM = (2.0, 4.0, 8.0)
HEIGHT_CAP_MM = 20.0
# Frame strides the contact filter is scored at (30, 15 and 10 Hz).
STRIDES = (1, 2, 3)


def logit(p):
    p = np.clip(p, P_FLOOR, 1 - P_FLOOR)
    return np.log(p / (1 - p))


def load(path):
    rows = np.genfromtxt(path, delimiter=",", names=True, dtype=None, encoding="utf-8", missing_values="", filling_values=np.nan)
    return rows


def filter_demo(t_ns, p, params):
    """The runtime's filter over one demonstration; returns the filtered p (nan when p is nan)."""
    onset, release = params["onset_rate_per_s"], params["release_rate_per_s"]
    scale, offset = params["logit_scale"], params["logit_offset"]
    bound = params["max_evidence"]
    lo, hi = float(logit(0.0)), float(logit(1.0))
    log_odds = float(logit(onset / (onset + release)))
    last = None
    out = np.full(len(p), np.nan)
    for i, (t, pi) in enumerate(zip(t_ns, p)):
        q = 1 / (1 + math.exp(-log_odds))
        dt = 0.0 if last is None else max(t - last, 0) * 1e-9
        last = t if last is None else max(t, last)
        stationary = onset / (onset + release)
        prior = stationary + (q - stationary) * math.exp(-(onset + release) * dt)
        log_odds = float(logit(prior))
        if not np.isfinite(pi):
            continue
        x = float(logit(pi))
        ev = scale * x + offset
        log_odds += min(max(ev, -bound), bound)
        log_odds = min(max(log_odds, lo), hi)
        out[i] = 1 / (1 + math.exp(-log_odds))
    return out


def logistic_fit(x, y, iters=50):
    """p(y=1|x) = sigmoid(a·x + b) by Newton's method (a small ridge keeps it finite when separable)."""
    w = np.zeros(2)
    X = np.stack([x, np.ones_like(x)], axis=1)
    for _ in range(iters):
        p = 1 / (1 + np.exp(-(X @ w)))
        g = X.T @ (p - y) + 1e-3 * w
        H = (X * (p * (1 - p))[:, None]).T @ X + 1e-3 * np.eye(2)
        w -= np.linalg.solve(H, g)
    return float(w[0]), float(w[1])


def height_basis(logit_p, height_m):
    """Per frame, per hinge k: max(min(h, cap) - above_k, 0) and logit * the same (h in mm)."""
    h = np.minimum(height_m * 1000.0, HEIGHT_CAP_MM)
    hinge = np.stack([np.maximum(h - a, 0.0) for a in HEIGHT_HINGES_MM], axis=1)
    return np.concatenate([hinge, hinge * logit_p[:, None]], axis=1)


def height_corrected_logit(logit_p, height_m, w):
    """The runtime's corrected log-odds; a frame without a height keeps its logit."""
    out = logit_p.copy()
    m = np.isfinite(height_m)
    out[m] = logit_p[m] + np.minimum(height_basis(logit_p[m], height_m[m]) @ w, 0.0)
    return out


def fit_height_evidence(logit_p, height_m, truth, iters=60, ridge=1e-3):
    """Logistic regression of the true state on the hinge basis with the logit as a fixed offset."""
    m = np.isfinite(height_m)
    X = height_basis(logit_p[m], height_m[m])
    y = truth[m].astype(float)
    off = logit_p[m]
    w = np.zeros(X.shape[1])
    for _ in range(iters):
        q = 1 / (1 + np.exp(-(X @ w + off)))
        g = X.T @ (q - y) / len(y) + ridge * w
        H = (X * (q * (1 - q))[:, None]).T @ X / len(y) + ridge * np.eye(len(w))
        w -= np.linalg.solve(H, g)
    return w


def f1(pred, truth):
    tp = np.sum(pred & truth)
    fp = np.sum(pred & ~truth)
    fn = np.sum(~pred & truth)
    return 0.0 if tp == 0 else 2 * tp / (2 * tp + fp + fn)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("frames_csv")
    ap.add_argument("--out")
    ap.add_argument(
        "--height-evidence-frames",
        nargs="+",
        help="vision_frames.csv files (training/validation) the height evidence is fitted on "
        "(default: FRAMES_CSV); more demonstrations hold more releases a tool hovers after",
    )
    args = ap.parse_args()
    r = load(args.frames_csv)
    demos = np.unique(r["demo"])
    truth = r["truth_contact"].astype(bool)
    p = r["p_raw"].astype(float)

    # Rates: transitions per second spent in the state they leave.
    onsets = releases = 0
    t_free = t_contact = 0.0
    for d in demos:
        m = r["demo"] == d
        t = r["capture_ns"][m] * 1e-9
        c = truth[m]
        dt = np.diff(t)
        t_free += float(np.sum(dt[~c[:-1]]))
        t_contact += float(np.sum(dt[c[:-1]]))
        onsets += int(np.sum(~c[:-1] & c[1:]))
        releases += int(np.sum(c[:-1] & ~c[1:]))
    onset_rate = max(onsets, 1) / max(t_free, 1e-9)
    release_rate = max(releases, 1) / max(t_contact, 1e-9)

    valid = np.isfinite(p)
    x = logit(p[valid])
    tv = truth[valid]
    a, b = logistic_fit(x, tv.astype(float))
    prior = float(np.mean(tv))
    offset = b - math.log(prior / (1 - prior))
    params = {
        "onset_rate_per_s": onset_rate,
        "release_rate_per_s": release_rate,
        "logit_scale": a,
        "logit_offset": offset,
    }

    # The filter must hold at the camera's rate and when frames are dropped: every score is the
    # mean F1 over frame strides 1, 2 and 3 (30, 15, 10 Hz) of these frames.
    def strided(d, stride):
        return np.flatnonzero(r["demo"] == d)[::stride]

    def mean_f1(filtered):
        scores = []
        for stride in STRIDES:
            idx = np.concatenate([strided(d, stride) for d in demos])
            out = np.concatenate([filtered(strided(d, stride)) for d in demos])
            scores.append(f1(np.where(np.isfinite(out), out, 0.0) > 0.5, truth[idx]))
        return float(np.mean(scores)), [round(float(f), 4) for f in scores]

    f1_raw, f1_raw_by_stride = mean_f1(lambda i: np.where(np.isfinite(p[i]), p[i], 0.0))
    # The measured rates and the logistic evidence are the model; how sticky the filter may be
    # (a multiplier on both rates: frames near a transition are not independent given the
    # state), how sharp the evidence is and its bound are chosen by F1 on these same frames.
    scores = {}
    for rate_mult in [1.0, 3.0, 10.0, 30.0, 100.0]:
        for sharpen in [0.5, 1.0, 2.0]:
            for bound in [1.0, 2.0, 4.0, 8.0]:
                trial = {
                    "onset_rate_per_s": onset_rate * rate_mult,
                    "release_rate_per_s": release_rate * rate_mult,
                    "logit_scale": a * sharpen,
                    "logit_offset": offset * sharpen,
                    "max_evidence": bound,
                }
                scores[(rate_mult, sharpen, bound)] = (
                    mean_f1(lambda i, trial=trial: filter_demo(r["capture_ns"][i], p[i], trial)),
                    trial,
                )
    best = max(scores, key=lambda k: scores[k][0][0])
    params = scores[best][1]
    f1_filter, f1_filter_by_stride = scores[best][0]
    # Enabled only for a gain above a few frames' worth (ties are noise) at every stride.
    enabled = all(f > r_ + 0.002 for f, r_ in zip(f1_filter_by_stride, f1_raw_by_stride))

    lo, hi = [], []
    for d in demos:
        m = r["demo"] == d
        tip = np.stack([r["tip_true_x_m"][m], r["tip_true_y_m"][m], r["tip_true_z_m"][m]], axis=1)
        lo.append(tip.min(axis=0))
        hi.append(tip.max(axis=0))
    box_min = np.mean(lo, axis=0).tolist()
    box_max = np.mean(hi, axis=0).tolist()
    rel_lo, rel_hi, onset_h, free_h = [], [], [], []
    for d in demos:
        m = r["demo"] == d
        tip = np.stack([r["tip_true_x_m"][m], r["tip_true_y_m"][m], r["tip_true_z_m"][m]], axis=1)
        start = np.median(tip[:START_FRAMES], axis=0)
        rel_lo.append(tip.min(axis=0) - start)
        rel_hi.append(tip.max(axis=0) - start)
        if "tip_height_m" in r.dtype.names:
            t, h = r["truth_contact"][m].astype(bool), r["tip_height_m"][m]
            onsets = np.flatnonzero(t & ~np.r_[False, t[:-1]])
            for i in onsets:
                onset_h.extend(h[i : i + ONSET_FRAMES][t[i : i + ONSET_FRAMES]])
            free_h.extend(h[~t])
    rel_min = np.mean(rel_lo, axis=0).tolist()
    rel_max = np.mean(rel_hi, axis=0).tolist()
    onset_h = np.array(onset_h, dtype=float)
    onset_h = onset_h[np.isfinite(onset_h)]
    free_h = np.array(free_h, dtype=float)
    free_h = free_h[np.isfinite(free_h)]
    geometry = None
    if len(onset_h):
        limit = float(np.percentile(onset_h, 99) + HEIGHT_MARGIN_M)
        geometry = {
            "free_height_m": limit,
            "onset_frames_measured": int(len(onset_h)),
            "onset_height_p50_p99_max_m": [float(np.percentile(onset_h, q)) for q in (50, 99, 100)],
            "free_frames_above_limit": float(np.mean(free_h > limit)) if len(free_h) else None,
        }

    height_evidence = None
    if "tip_height_m" in r.dtype.names:
        sources = args.height_evidence_frames or [args.frames_csv]
        fr = [load(f) for f in sources]
        hp = np.concatenate([x["p_raw"].astype(float) for x in fr])
        hm = np.concatenate([x["tip_height_m"].astype(float) for x in fr])
        ht = np.concatenate([x["truth_contact"].astype(bool) for x in fr])
        hv = np.isfinite(hp)
        lv = logit(np.where(hv, hp, 0.5))
        w = fit_height_evidence(lv[hv], hm[hv], ht[hv])
        corrected = height_corrected_logit(lv, hm, w)
        n = len(HEIGHT_HINGES_MM)
        height_evidence = {
            "height_evidence": [[a, float(w[k]), float(w[n + k])] for k, a in enumerate(HEIGHT_HINGES_MM)],
            "height_evidence_frames": sources,
            "height_evidence_frame_count": int(len(ht)),
            "f1_classifier_alone": f1(hv & (hp > 0.5), ht),
            "f1_with_height_evidence": f1(hv & (corrected > 0), ht),
        }
        if geometry:
            geometry.update(height_evidence)

    result = {
        "source": args.frames_csv,
        "demos": [int(d) for d in demos],
        "frames": int(len(truth)),
        "contact_filter": params,
        "f1_on_these_frames": {
            "strides": list(STRIDES),
            "classifier_alone": f1_raw_by_stride,
            "filter_best": f1_filter_by_stride,
            "grid (rate_mult, sharpen, max_evidence): mean over strides": {str(k): v[0][0] for k, v in scores.items()},
        },
        "enabled": bool(enabled),
        "position_box": {"box_min_m": box_min, "box_max_m": box_max},
        "position_box_relative_to_start": {"box_min_m": rel_min, "box_max_m": rel_max},
        "contact_geometry": geometry,
    }
    print(json.dumps(result, indent=2))
    print(f"\n# F1 on these frames (strides {STRIDES}): classifier alone {f1_raw_by_stride}, with the filter {f1_filter_by_stride}")
    print(f"[vision.contact_filter]\nenabled = {str(enabled).lower()}")
    print(f"onset_rate_per_s = {params['onset_rate_per_s']:.4g}\nrelease_rate_per_s = {params['release_rate_per_s']:.4g}")
    print(f"logit_scale = {params['logit_scale']:.4g}\nlogit_offset = {params['logit_offset']:.4g}")
    print(f"max_evidence = {params['max_evidence']}")
    print("\n[vision.position]  # source: whichever haptics eval measures more accurate")
    print("box_relative_to_start = true")
    print("box_min_m = [" + ", ".join(f"{v:.5f}" for v in rel_min) + "]")
    print("box_max_m = [" + ", ".join(f"{v:.5f}" for v in rel_max) + "]")
    if geometry:
        print(f"\n[vision.contact_geometry]\nenabled = true\nfree_height_m = {geometry['free_height_m']:.4f}")
        if height_evidence:
            print(
                f"# F1 on these frames: classifier alone {height_evidence['f1_classifier_alone']:.4f}, "
                f"with the height evidence {height_evidence['f1_with_height_evidence']:.4f}"
            )
            rows = ", ".join(f"[{a:.1f}, {w_:.4f}, {v:.4f}]" for a, w_, v in height_evidence["height_evidence"])
            print(f"height_evidence = [{rows}]")
    if args.out:
        with open(args.out, "w") as f:
            json.dump(result, f, indent=2)
            f.write("\n")


if __name__ == "__main__":
    main()
