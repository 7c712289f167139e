"""Moves a contact model's decision point to the threshold that maximises per-frame F1 through the Rust
pipeline, chosen on training/validation frames only, and folds it into the model.

Why: `train_contact.py` and `finetune_contact.py` calibrate on the *labelled* frames (every 5th or 20th,
crowd votes), which sit densely around transitions; the runtime judges every 30 Hz frame, and the crowd
majority calls contact a little longer than the sensor does after a release. This picks t on the frames
`haptics eval --split validation --report DIR` wrote (`DIR/vision_frames.csv`, column `p_raw`, the
classifier's own output with the model in use, against `truth_contact`), then adds -logit(t) to the
contact logit (the last Gemm's bias), so every consumer keeps reading p >= 0.5. onnx and numpy only.

  python3 models/fold_threshold.py models/onnx/contact_small_cnn.onnx VAL/vision_frames.csv --out OUT.onnx \
      [--result results/x.json]

The script prints the thresholded F1 grid and the shifted `p_raw` a re-run would record, so
`calibrate_vision.py` can be fitted on the same frames without re-running the pipeline (`--write-frames`).
"""
import argparse
import csv
import json
import math
import sys

import numpy as np


def load_frames(paths):
    p, y, rows = [], [], []
    for path in paths:
        with open(path, newline="") as f:
            for i, r in enumerate(csv.DictReader(f)):
                for key in ("p_raw", "truth_contact"):
                    if key not in r:
                        sys.exit(f"{path}: no column `{key}` (expected haptics eval's vision_frames.csv)")
                if r["p_raw"] == "":
                    p.append(0.0)  # an invalid estimate is scored as no contact, as haptics eval does
                else:
                    try:
                        p.append(float(r["p_raw"]))
                    except ValueError:
                        sys.exit(f"{path}: row {i + 2}: p_raw `{r['p_raw']}` is not a number")
                y.append(r["truth_contact"] == "1")
                rows.append(r)
    return np.array(p), np.array(y), rows


def f1_at(p, y, t):
    c = p > t
    tp, fp, fn = int((c & y).sum()), int((c & ~y).sum()), int((~c & y).sum())
    return 2 * tp / max(2 * tp + fp + fn, 1), fp, fn


def logit(x):
    return math.log(x / (1 - x))


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("onnx")
    ap.add_argument("frames_csv", nargs="+", help="vision_frames.csv of training/validation runs with this model")
    ap.add_argument("--out", required=True)
    ap.add_argument("--result", help="JSON file for the grid and the chosen threshold")
    ap.add_argument("--write-frames", nargs="*", default=[],
                    help="for each frames_csv, a copy with p_raw shifted as the folded model outputs it")
    args = ap.parse_args()
    import onnx
    from onnx import numpy_helper

    p, y, rows = load_frames(args.frames_csv)
    if not y.any():
        sys.exit(f"{args.frames_csv}: no frame in contact: cannot choose a threshold")
    grid = [round(t, 3) for t in np.arange(0.2, 0.81, 0.05)]
    scores = {t: f1_at(p, y, t) for t in grid}
    for t in grid:
        f1, fp, fn = scores[t]
        print(f"t {t:.2f}: F1 {f1:.4f} (FP {fp}, FN {fn})")
    best = max(grid, key=lambda t: (scores[t][0], -abs(t - 0.5)))
    print(f"chosen t = {best:.2f} (F1 {scores[best][0]:.4f}; at 0.5: {f1_at(p, y, 0.5)[0]:.4f}) on {len(p)} frames")

    model = onnx.load(args.onnx)
    gemms = [n for n in model.graph.node if n.op_type == "Gemm"]
    if not gemms:
        sys.exit(f"{args.onnx}: no Gemm node (expected the small-CNN export)")
    bias_name = gemms[-1].input[2]
    init = {i.name: i for i in model.graph.initializer}
    if bias_name not in init:
        sys.exit(f"{args.onnx}: the last Gemm's bias `{bias_name}` is not an initializer")
    bias = numpy_helper.to_array(init[bias_name]).copy()
    if bias.shape != (2,):
        sys.exit(f"{args.onnx}: the last Gemm's bias has shape {bias.shape}, expected (2,)")
    bias[1] -= np.float32(logit(best))
    init[bias_name].CopyFrom(numpy_helper.from_array(bias.astype(np.float32), bias_name))
    onnx.checker.check_model(model)
    onnx.save(model, args.out)
    print(f"wrote {args.out}")

    if args.write_frames:
        if len(args.write_frames) != len(args.frames_csv):
            sys.exit("--write-frames needs one output per frames_csv")
        shift = logit(best)
        for src, dst in zip(args.frames_csv, args.write_frames):
            with open(src, newline="") as f:
                reader = csv.DictReader(f)
                out_rows = list(reader)
                fields = reader.fieldnames
            for r in out_rows:
                if r["p_raw"] != "":
                    q = min(max(float(r["p_raw"]), 1e-12), 1 - 1e-12)
                    r["p_raw"] = f"{1 / (1 + math.exp(-(logit(q) - shift))):.6f}"
            with open(dst, "w", newline="") as f:
                w = csv.DictWriter(f, fieldnames=fields)
                w.writeheader()
                w.writerows(out_rows)
    if args.result:
        with open(args.result, "w") as f:
            json.dump(dict(onnx_in=args.onnx, onnx_out=args.out, frames=args.frames_csv, frame_count=len(p),
                           threshold=best, grid={str(t): dict(f1=s[0], fp=s[1], fn=s[2]) for t, s in scores.items()}),
                      f, indent=2)


if __name__ == "__main__":
    main()
