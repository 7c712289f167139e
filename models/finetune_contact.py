"""Fine-tunes a committed small-CNN contact model on a denser-labelled twin export, with hard examples
oversampled, and re-calibrates its threshold on training/validation frames only.

Why: the errors that remain through the Rust pipeline are at contact transitions, and the default export
labels every 20th frame, so a 0.2 s transition gets about one labelled image. A scenario identical to the
suite but with `[labels] contact_stride_frames = 5` (same seed, so the same demonstrations, images and
crowd votes on the frames both label) gives four times the labelled frames, most of the new ones near
transitions. The starting point is the committed ONNX model (BatchNorm already folded into the convs), so
this costs minutes, not the full training run.

  haptics dataset export --scenario silicone-dense.toml --out $HAPTICS_DATA/sil-dense --demos 0,...,23
  TORCH_THREADS=1 python3 models/finetune_contact.py --data sil-dense --init models/onnx/contact_small_cnn.onnx \
      --out /tmp/contact_small_cnn.onnx --calibrate-split validation --minutes 12

Scale (`--scale-range LO HI`, default 1 1: off): each training crop is cut from a window of side
CROP / s around its (jittered) centre and resized to CROP, s drawn log-uniformly in [LO, HI], so the
tool appears s times its size in the training views. Why: the training demonstrations come from four
camera poses at nearly one depth, and the classifier misses bites seen from farther cameras (a smaller
tool in the same 234 px crop); the runtime's crop stays the fixed one of the I/O contract.

Hard examples: frames whose label the initial model gets wrong (|p - label| > 0.35) are drawn
`--hard-weight` times as often. Labels (`--labels`): the averaged crowd votes (soft targets, default; no force
sensor is read, contact_gt is only reported) or contact_gt (the _gt variants), as in train_contact.py. The
threshold is calibrated against the same kind of label on `--calibrate-split` (the suite's validation split;
realistic has none: its training frames) and folded into the last bias, as train_contact.py does.
"""
import argparse
import json
import os
import sys

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import common as C
from train_contact import augment_crops, calibrate, export, kp4, metrics, predict

JITTER = 40


class FoldedSmallCNN(nn.Module):
    """The small CNN as exported: BatchNorm folded into the conv biases (the fine-tune keeps it folded, so the
    weights load one to one from the ONNX file and the export has the same graph)."""

    def __init__(self):
        super().__init__()
        ch = [3, 8, 16, 32, 16, 8, 4]
        layers = []
        for i in range(6):
            layers += [nn.Conv2d(ch[i], ch[i + 1], 3, stride=2 if i == 0 else 1, padding=1), nn.ReLU(inplace=True)]
            if i in (2, 5):
                layers.append(nn.AvgPool2d(2, 2))
        self.features = nn.Sequential(*layers)
        self.fc = nn.Sequential(nn.Flatten(), nn.Linear(4 * 29 * 29, 100), nn.ReLU(inplace=True), nn.Linear(100, 2))

    def forward(self, crop):
        return self.fc(self.features(crop))


def load_onnx(model, path):
    import onnx
    from onnx import numpy_helper
    g = onnx.load(path).graph
    init = {i.name: numpy_helper.to_array(i) for i in g.initializer}
    convs = [n for n in g.node if n.op_type == "Conv"]
    gemms = [n for n in g.node if n.op_type == "Gemm"]
    mods = [m for m in model.modules() if isinstance(m, (nn.Conv2d, nn.Linear))]
    assert len(convs) + len(gemms) == len(mods), f"{path}: {len(convs)} Conv + {len(gemms)} Gemm, expected {len(mods)}"
    with torch.no_grad():
        for m, n in zip(mods, convs + gemms):
            w, b = init[n.input[1]], init[n.input[2]]
            assert tuple(m.weight.shape) == w.shape, f"{path}: {n.input[1]} {w.shape} vs {tuple(m.weight.shape)}"
            m.weight.copy_(torch.from_numpy(w)); m.bias.copy_(torch.from_numpy(b))


def windows(data, split, margin):
    """Per labelled frame of `split`: a (234 + 2*margin)^2 window of the LEFT image around keypoint 4 (uint8),
    its origin, the crop centre, the crowd label, contact_gt, demo and frame. Cached."""
    path = os.path.join(C.CACHE_DIR, f"contact_win{margin}_{os.path.basename(data)}_{split}.npz")
    if os.path.exists(path):
        z = np.load(path)
        return {k: z[k] for k in z.files}
    fs = [f for f in C.load_suite(data) if f["split"] == split and f["left"] and np.isfinite(f["crowd"])]
    ws = C.CROP + 2 * margin
    win, origin, centre = [], [], []
    for f in fs:
        im = C.load_rgb(f["left"])
        cu, cv = kp4(f)
        wx0 = min(max(int(np.floor(cu + 0.5)) - ws // 2, 0), C.W - ws)
        wy0 = min(max(int(np.floor(cv + 0.5)) - ws // 2, 0), C.H - ws)
        win.append(im[wy0:wy0 + ws, wx0:wx0 + ws]); origin.append((wx0, wy0)); centre.append((cu, cv))
    z = dict(win=np.stack(win), origin=np.array(origin, np.int32), centre=np.array(centre, np.float32),
             crowd=np.array([f["crowd"] for f in fs], np.float32), gt=np.array([f["contact_gt"] for f in fs], np.int64),
             demo=np.array([f["demo"] for f in fs]), frame=np.array([f["frame"] for f in fs]))
    os.makedirs(C.CACHE_DIR, exist_ok=True)
    np.savez(path, **z)
    return z


def crops_at(z, idx, offsets, scales=None):
    """234x234 crops (uint8 NHWC) with the runtime's crop rule at centre + offset, clamped to the image, then to
    the window. With `scales`, each crop is a (CROP / s)^2 square resized to CROP with antialiasing: the tool
    looks s times its size."""
    ws = z["win"].shape[1]
    out = []
    for j, (i, (du, dv)) in enumerate(zip(idx, offsets)):
        side = C.CROP if scales is None else min(int(round(C.CROP / scales[j])), ws)
        x0, y0 = C.crop_origin(z["centre"][i, 0] + du, z["centre"][i, 1] + dv, size=side)
        x0 = min(max(x0 - z["origin"][i, 0], 0), ws - side)
        y0 = min(max(y0 - z["origin"][i, 1], 0), ws - side)
        patch = z["win"][i, y0:y0 + side, x0:x0 + side]
        if side != C.CROP:
            t = torch.from_numpy(np.ascontiguousarray(patch)).permute(2, 0, 1)[None].float()
            t = F.interpolate(t, size=(C.CROP, C.CROP), mode="bilinear", antialias=True, align_corners=False)
            patch = t[0].permute(1, 2, 0).round().clamp(0, 255).to(torch.uint8).numpy()
        out.append(patch)
    return np.stack(out)


def exact(z):
    return crops_at(z, range(len(z["win"])), np.zeros((len(z["win"]), 2)))


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--data", required=True, help="export directory under $HAPTICS_DATA (dense labels)")
    ap.add_argument("--init", required=True, help="the committed ONNX model to start from")
    ap.add_argument("--out", required=True, help="where the fine-tuned, re-calibrated ONNX model goes")
    ap.add_argument("--calibrate-split", default="validation", help="validation, or train where there is none")
    ap.add_argument("--minutes", type=float, default=10)
    ap.add_argument("--lr", type=float, default=2e-4)
    ap.add_argument("--wd", type=float, default=1e-4)
    ap.add_argument("--bs", type=int, default=32)
    ap.add_argument("--jitter-px", type=int, default=JITTER)
    ap.add_argument("--scale-range", type=float, nargs=2, default=[1.0, 1.0], metavar=("LO", "HI"),
                    help="apparent tool size factor drawn log-uniformly per training crop (1 1: off)")
    ap.add_argument("--hard-weight", type=float, default=4.0)
    ap.add_argument("--labels", default="crowd", choices=["crowd", "gt"],
                    help="training and calibration targets: the averaged crowd votes, or contact_gt (the _gt variants)")
    ap.add_argument("--result", default=None, help="JSON file for the run's numbers")
    args = ap.parse_args()
    C.seed_all()
    lo, hi = args.scale_range
    if not (0.5 <= lo <= hi <= 2.0):
        ap.error(f"--scale-range {lo} {hi}: need 0.5 <= LO <= HI <= 2")
    # The window must hold the largest (smallest-s) crop at the largest jitter.
    margin = args.jitter_px + max(0, int(np.ceil((C.CROP / lo - C.CROP) / 2)))
    t = C.Timer()
    tr = windows(args.data, "train", margin)
    ca = tr if args.calibrate_split == "train" else windows(args.data, args.calibrate_split, margin)
    print(f"[ft] {len(tr['win'])} train frames (crowd mean {tr['crowd'].mean():.2f}), {len(ca['win'])} "
          f"{args.calibrate_split} frames; loaded in {t():.0f} s", flush=True)
    target = tr["crowd"] if args.labels == "crowd" else tr["gt"].astype(np.float32)
    calib_target = ca["crowd"] if args.labels == "crowd" else ca["gt"].astype(np.float32)
    model = FoldedSmallCNN()
    load_onnx(model, args.init)
    tr_exact, ca_exact = exact(tr), exact(ca)
    p0 = predict(model, tr_exact)
    hard = np.abs(p0 - target) > 0.35
    pc0 = predict(model, ca_exact)
    res = dict(init=args.init, data=args.data, labels=args.labels, train_frames=int(len(p0)), hard_frames=int(hard.sum()),
               calibrate_split=args.calibrate_split, before=dict(
                   train_vs_crowd=metrics(p0, (tr["crowd"] >= 0.5).astype(np.int64))["pooled"],
                   calib_vs_crowd=metrics(pc0, (ca["crowd"] >= 0.5).astype(np.int64))["pooled"],
                   calib_vs_gt=metrics(pc0, ca["gt"])["pooled"]))
    print(f"[ft] before: {json.dumps(res['before'])}; {hard.sum()} hard frames", flush=True)
    w = np.where(hard, args.hard_weight, 1.0)
    w = w / w.sum()
    opt = torch.optim.Adam(model.parameters(), lr=args.lr, weight_decay=args.wd)
    rng = np.random.RandomState(C.SEED)
    t = C.Timer()
    steps, losses = 0, []
    model.train()
    while t() < args.minutes * 60:
        idx = rng.choice(len(w), args.bs, p=w)
        off = rng.uniform(-args.jitter_px, args.jitter_px, (args.bs, 2))
        scales = None if lo == hi == 1.0 else np.exp(rng.uniform(np.log(lo), np.log(hi), args.bs))
        x = augment_crops(crops_at(tr, idx, off, scales), rng, geometric=False)
        y = torch.from_numpy(target[idx])
        loss = F.cross_entropy(model(x), torch.stack([1 - y, y], 1))
        opt.zero_grad(); loss.backward(); opt.step()
        losses.append(loss.item()); steps += 1
        if steps % 50 == 0:
            print(f"[ft] step {steps} t={t():.0f}s loss(50)={np.mean(losses[-50:]):.4f}", flush=True)
    # The initial model already carries its folded threshold; calibrate on top of it.
    th = calibrate(model, ca_exact, calib_target)
    pc = predict(model, ca_exact)
    res.update(steps=steps, minutes=args.minutes, lr=args.lr, hard_weight=args.hard_weight, jitter_px=args.jitter_px,
               scale_range=[lo, hi],
               threshold_on_top=th, loss_last=float(np.mean(losses[-50:])) if losses else None, after=dict(
                   calib_vs_crowd=metrics(pc, (ca["crowd"] >= 0.5).astype(np.int64))["pooled"],
                   calib_vs_gt=metrics(pc, ca["gt"])["pooled"]))
    print(f"[ft] after ({steps} steps, threshold {th:.3f} folded): {json.dumps(res['after'])}", flush=True)
    export(model, args.out)
    res["onnx"] = args.out
    if args.result:
        C.save_json(args.result, res)


if __name__ == "__main__":
    main()
