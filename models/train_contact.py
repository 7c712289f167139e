"""Contact classifiers on a 234x234 crop of the LEFT 960x540 view centred on keypoint 4 (jaw-1 middle).

Input  crop   [1,3,234,234]  [0,1], ImageNet-normalised
Output logits [1,2]          p(contact) = softmax(logits)[1]

Models: the paper's small CNN (6 conv 8-16-32-16-8-4, stride 2 first, avg-pool after every 3 convs,
FC 100, 2 outputs) and torchvision efficientnet_b3(weights=None) with a 2-way head.
Labels: averaged crowd labels (soft targets, default) or contact_gt (comparison).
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

JITTER = 75


class SmallCNN(nn.Module):
    def __init__(self):
        super().__init__()
        ch = [3, 8, 16, 32, 16, 8, 4]
        layers = []
        for i in range(6):
            # BatchNorm after each conv (not in the paper): without it the net did not leave the label prior
            # within the few hundred Adam steps this CPU allows; it folds into the conv at inference.
            layers += [nn.Conv2d(ch[i], ch[i + 1], 3, stride=2 if i == 0 else 1, padding=1, bias=False),
                       nn.BatchNorm2d(ch[i + 1]), nn.ReLU(inplace=True)]
            if i in (2, 5):
                layers.append(nn.AvgPool2d(2, 2))
        self.features = nn.Sequential(*layers)        # 234 -> 117 -> pool 58 -> pool 29
        self.fc = nn.Sequential(nn.Flatten(), nn.Linear(4 * 29 * 29, 100), nn.ReLU(inplace=True), nn.Linear(100, 2))

    def forward(self, crop):
        return self.fc(self.features(crop))


def efficientnet_b3():
    import torchvision
    m = torchvision.models.efficientnet_b3(weights=None)
    m.classifier[1] = nn.Linear(m.classifier[1].in_features, 2)
    return m


MODELS = dict(small_cnn=SmallCNN, efficientnet_b3=efficientnet_b3)


def kp4(f):
    return float(f["kl"][4, 0]), float(f["kl"][4, 1])


def cache_full(suite, split, require_crowd):
    """Full left images (uint8) of the contact-labelled frames, for jittered crops."""
    path = os.path.join(C.CACHE_DIR, f"contact_full_{suite}_{split}.npz")
    if os.path.exists(path):
        z = np.load(path)
        return z["imgs"], z["centre"], z["crowd"], z["gt"], z["demo"]
    fs = [f for f in C.load_suite(suite) if f["split"] == split and f["left"] and (not require_crowd or np.isfinite(f["crowd"]))]
    imgs = np.stack([C.load_rgb(f["left"]) for f in fs])
    centre = np.array([kp4(f) for f in fs], np.float32)
    crowd = np.array([f["crowd"] for f in fs], np.float32)
    gt = np.array([f["contact_gt"] for f in fs], np.int64)
    demo = np.array([f["demo"] for f in fs])
    os.makedirs(C.CACHE_DIR, exist_ok=True)
    np.savez(path, imgs=imgs, centre=centre, crowd=crowd, gt=gt, demo=demo)
    return imgs, centre, crowd, gt, demo


def cache_crops(suite, split):
    """Exact (un-jittered) crops of every image frame of a split, for evaluation."""
    path = os.path.join(C.CACHE_DIR, f"contact_crops_{suite}_{split}.npz")
    if os.path.exists(path):
        z = np.load(path)
        return z["crops"], z["gt"], z["crowd"], z["demo"], z["frame"]
    fs = [f for f in C.load_suite(suite) if f["split"] == split and f["left"]]
    crops = []
    for f in fs:
        im = C.load_rgb(f["left"])
        x0, y0 = C.crop_origin(*kp4(f))
        crops.append(im[y0:y0 + C.CROP, x0:x0 + C.CROP])
    z = dict(crops=np.stack(crops), gt=np.array([f["contact_gt"] for f in fs]), crowd=np.array([f["crowd"] for f in fs], np.float32),
             demo=np.array([f["demo"] for f in fs]), frame=np.array([f["frame"] for f in fs]))
    np.savez(path, **z)
    return z["crops"], z["gt"], z["crowd"], z["demo"], z["frame"]


MEAN = torch.tensor(C.IMAGENET_MEAN).view(1, 3, 1, 1)
STD = torch.tensor(C.IMAGENET_STD).view(1, 3, 1, 1)


def norm(u8_nhwc):
    x = torch.from_numpy(np.ascontiguousarray(u8_nhwc)).permute(0, 3, 1, 2).float() / 255.0
    return (x - MEAN) / STD


def augment_batch(imgs, centre, idx, rng, jitter=JITTER, geometric=True):
    """Paper augmentations, vectorised over the batch: crop-centre jitter +-75 px, flips, random rotation
    (+-15 deg), colour jitter (brightness / contrast / saturation), random erasing. `jitter` and `geometric`
    (rotation and erasing) can be lightened: EfficientNet-B3 from scratch did not leave the label prior within
    the CPU budget under the full set (train loss 0.688 after 400 steps)."""
    out = []
    for i in idx:
        cu, cv = centre[i] + rng.uniform(-jitter, jitter, 2)
        x0, y0 = C.crop_origin(cu, cv)
        out.append(imgs[i, y0:y0 + C.CROP, x0:x0 + C.CROP])
    return augment_crops(np.stack(out), rng, geometric)


def augment_crops(crops_u8, rng, geometric=True):
    """The augmentations after the crop (flips, rotation, colour, erasing) on uint8 NHWC crops; normalised NCHW."""
    x = torch.from_numpy(np.ascontiguousarray(crops_u8)).permute(0, 3, 1, 2).float() / 255.0
    b = x.shape[0]
    hf = torch.from_numpy(rng.rand(b) < 0.5)
    x[hf] = x[hf].flip(-1)
    vf = torch.from_numpy(rng.rand(b) < 0.2)
    x[vf] = x[vf].flip(-2)
    ang = torch.from_numpy(np.where(rng.rand(b) < (0.3 if geometric else 0.0), rng.uniform(-15, 15, b), 0.0) * np.pi / 180).float()
    theta = torch.zeros(b, 2, 3)
    theta[:, 0, 0] = torch.cos(ang); theta[:, 0, 1] = -torch.sin(ang)
    theta[:, 1, 0] = torch.sin(ang); theta[:, 1, 1] = torch.cos(ang)
    grid = F.affine_grid(theta, list(x.shape), align_corners=False)
    x = F.grid_sample(x, grid, mode="bilinear", padding_mode="reflection", align_corners=False)
    def u(lo, hi):
        return torch.from_numpy(rng.uniform(lo, hi, (b, 1, 1, 1))).float()
    x = x * u(0.7, 1.3)                                              # brightness
    m = x.mean((1, 2, 3), keepdim=True)
    x = (x - m) * u(0.7, 1.3) + m                                    # contrast
    g = (0.299 * x[:, :1] + 0.587 * x[:, 1:2] + 0.114 * x[:, 2:3])
    x = (x - g) * u(0.7, 1.3) + g                                    # saturation
    x = x * (1 + torch.from_numpy(rng.uniform(-0.05, 0.05, (b, 3, 1, 1))).float())  # mild colour cast
    for j in range(b):                                               # random erasing
        if geometric and rng.rand() < 0.3:
            eh, ew = rng.randint(15, 50, 2)
            ey, ex = rng.randint(0, C.CROP - eh), rng.randint(0, C.CROP - ew)
            x[j, :, ey:ey + eh, ex:ex + ew] = torch.from_numpy(rng.rand(3, 1, 1)).float()
    x = x.clamp(0, 1)
    return (x - MEAN) / STD


@torch.no_grad()
def predict(model, crops_u8, bs=32):
    model.eval()
    ps = []
    for s in range(0, len(crops_u8), bs):
        ps.append(F.softmax(model(norm(crops_u8[s:s + bs])), 1)[:, 1].numpy())
    return np.concatenate(ps)


def metrics(p, gt, demo=None):
    def m(p, gt):
        pr = p >= 0.5
        tp = int((pr & (gt == 1)).sum()); fp = int((pr & (gt == 0)).sum()); fn = int((~pr & (gt == 1)).sum())
        acc = float((pr == (gt == 1)).mean())
        prec = tp / (tp + fp) if tp + fp else 0.0
        rec = tp / (tp + fn) if tp + fn else 0.0
        f1 = 2 * prec * rec / (prec + rec) if prec + rec else 0.0
        return dict(accuracy=acc, precision=prec, recall=rec, f1=f1)
    r = dict(pooled=m(p, gt), n=int(len(gt)), positives=int(gt.sum()))
    if demo is not None:
        per = [m(p[demo == d], gt[demo == d]) for d in np.unique(demo) if gt[demo == d].sum() > 0]
        r["per_demo_mean"] = {k: float(np.mean([x[k] for x in per])) for k in per[0]}
        r["per_demo_std"] = {k: float(np.std([x[k] for x in per])) for k in per[0]}
    return r


def train(model, data, val, label, epochs, lr, wd, bs, minutes, ckpt, tag, select_on_train=False, aug=None):
    imgs, centre, crowd, gt, _ = data
    target = crowd if label == "crowd" else gt.astype(np.float32)
    opt = torch.optim.Adam(model.parameters(), lr=lr, weight_decay=wd)
    rng = np.random.RandomState(C.SEED)
    t = C.Timer(); best = None; log = []
    for ep in range(epochs):
        model.train()
        perm = rng.permutation(len(imgs))
        tl = []
        for s in range(0, len(perm), bs):
            idx = perm[s:s + bs]
            if len(idx) < 2:
                continue
            x = augment_batch(imgs, centre, idx, rng, **(aug or {}))
            y = torch.from_numpy(target[idx])
            loss = F.cross_entropy(model(x), torch.stack([1 - y, y], 1))  # soft targets
            opt.zero_grad(); loss.backward(); opt.step()
            tl.append(loss.item())
            if t() > minutes * 60:
                break
        if select_on_train:
            score = -float(np.mean(tl)); vm = None
        else:
            vc, vgt, vcrowd = val
            pv = predict(model, vc)
            vt = vcrowd if label == "crowd" else vgt.astype(np.float32)
            # model selection on validation loss against the same kind of label
            score = -float(np.mean(-(vt * np.log(pv + 1e-6) + (1 - vt) * np.log(1 - pv + 1e-6))))
            vm = metrics(pv, vgt)["pooled"]
        log.append(dict(epoch=ep + 1, t=t(), train_loss=float(np.mean(tl)), sel=score, val_vs_gt=vm))
        if best is None or score > best:
            best = score; torch.save(model.state_dict(), ckpt)
        # every epoch: an epoch takes minutes on this CPU, and the log is how a run is watched
        print(f"[{tag}] ep {ep + 1} t={t():.0f}s train={np.mean(tl):.4f} sel={score:.4f} val={vm}", flush=True)
        if t() > minutes * 60:
            print(f"[{tag}] time budget reached after {ep + 1} epochs", flush=True)
            break
    model.load_state_dict(torch.load(ckpt))
    return model, log


def calibrate(model, crops_u8, labels):
    """Moves the decision point p = 0.5 to the threshold that maximises F1 against `labels` >= 0.5 (the crowd
    majority for crowd-trained models, contact_gt for the _gt variants) on `crops_u8`, by adding -logit(t) to the contact logit (the last Linear's bias), so every
    consumer keeps reading p >= 0.5 (the runtime's hysteresis sits around it). Soft crowd targets make the raw
    model conservative near transitions. A crowd model is calibrated with crowd labels only, so it needs no force
    sensor. Returns t."""
    p = predict(model, crops_u8)
    target = np.asarray(labels) >= 0.5
    best_t, best_f1 = 0.5, -1.0
    for t in np.arange(0.05, 0.951, 0.025):
        pr = p >= t
        tp = (pr & target).sum(); fp = (pr & ~target).sum(); fn = (~pr & target).sum()
        f1 = 2 * tp / max(2 * tp + fp + fn, 1)
        if f1 > best_f1 + 1e-9:
            best_t, best_f1 = float(t), float(f1)
    fold_threshold(model, best_t)
    return best_t


def fold_threshold(model, t):
    """Adds -logit(t) to the contact logit, so softmax p >= 0.5 of the result equals p >= t of `model`."""
    head = [m for m in model.modules() if isinstance(m, nn.Linear)][-1]
    with torch.no_grad():
        head.bias[1] -= float(np.log(t / (1 - t)))


def folded_threshold(model_name, label, suite):
    """The threshold folded into an export, from results/contact_<model>.json (None: not calibrated)."""
    path = os.path.join(C.MODELS_DIR, "results", f"contact_{model_name}.json")
    res = json.load(open(path)) if os.path.exists(path) else {}
    return res.get(label, {}).get(f"threshold_{suite}")


def exact_crops(full):
    """Un-jittered crops of cached full images (imgs, centre, ...)."""
    out = []
    for i in range(len(full[0])):
        x0, y0 = C.crop_origin(*full[1][i])
        out.append(full[0][i, y0:y0 + C.CROP, x0:x0 + C.CROP])
    return np.stack(out)


def export(model, path):
    model.eval()
    torch.onnx.export(model, (torch.zeros(1, 3, C.CROP, C.CROP),), path, input_names=["crop"], output_names=["logits"],
                      dynamic_axes={"crop": {0: "N"}, "logits": {0: "N"}}, opset_version=17, dynamo=False)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--model", default="small_cnn", choices=list(MODELS))
    ap.add_argument("--labels", default="crowd,gt")
    ap.add_argument("--epochs", type=int, default=150)
    ap.add_argument("--minutes", type=float, default=4)
    ap.add_argument("--ft-minutes", type=float, default=2)
    ap.add_argument("--lr", type=float, default=1e-3)
    ap.add_argument("--wd", type=float, default=1e-4)
    ap.add_argument("--bs", type=int, default=32)
    ap.add_argument("--onnx-out", default=None, help="where the silicone crowd-label model goes (default models/onnx)")
    ap.add_argument("--no-finetune", action="store_true")
    ap.add_argument("--jitter-px", type=float, default=JITTER, help="crop-centre jitter (paper: 75)")
    ap.add_argument("--no-geometric", action="store_true", help="no random rotation or erasing (paper: both)")
    ap.add_argument("--calibrate-only", action="store_true",
                    help="load the trained checkpoints instead of training; calibrate, export and score them")
    args = ap.parse_args()
    os.makedirs(C.CKPT_DIR, exist_ok=True); os.makedirs(C.ONNX_DIR, exist_ok=True)
    tr = cache_full("silicone", "train", True)
    va_full = cache_full("silicone", "validation", True)
    val = (exact_crops(va_full), va_full[3], va_full[2])
    rtr = cache_full("realistic", "train", True)
    st = cache_crops("silicone", "test")
    rt = cache_crops("realistic", "test")
    print(f"[contact] train {len(tr[0])} (crowd mean {tr[2].mean():.2f}, gt mean {tr[3].mean():.2f}), val {len(val[0])}, "
          f"realistic ft {len(rtr[0])}, test silicone {len(st[0])} realistic {len(rt[0])}", flush=True)
    out_path = os.path.join(C.MODELS_DIR, "results", f"contact_{args.model}.json")
    res = json.load(open(out_path)) if os.path.exists(out_path) else {}
    aug = dict(jitter=args.jitter_px, geometric=not args.no_geometric)
    for label in args.labels.split(","):
        C.seed_all()
        tag = f"{args.model}-{label}"
        t = C.Timer()
        model = MODELS[args.model]()
        ckpt = os.path.join(C.CKPT_DIR, f"contact_{args.model}_{label}.pt")
        if args.calibrate_only:
            model.load_state_dict(torch.load(ckpt)); log = res.get(label, {}).get("log_tail", [])
            r = {k: v for k, v in res.get(label, {}).items() if k in ("train_s", "epochs", "params", "augmentation", "log_tail")}
        else:
            model, log = train(model, tr, val, label, args.epochs, args.lr, args.wd, args.bs, args.minutes, ckpt, tag, aug=aug)
            r = dict(train_s=t(), epochs=len(log), params=sum(p.numel() for p in model.parameters()), augmentation=aug)
        r["silicone_test_uncalibrated"] = metrics(predict(model, st[0]), st[1], st[3])
        # decision threshold from the validation split's crowd labels, folded into the model
        r["threshold_silicone"] = calibrate(model, val[0], val[2] if label == "crowd" else val[1])
        print(f"[contact] {tag} threshold {r['threshold_silicone']:.3f} (validation split) folded in", flush=True)
        suffix = "" if label == "crowd" else "_gt"
        out = os.path.join(C.ONNX_DIR, f"contact_{args.model}{suffix}.onnx")
        if args.onnx_out and label == "crowd":
            out = args.onnx_out
        if label == "crowd" or args.model == "small_cnn":
            export(model, out); r["onnx"] = out
        r["silicone_test"] = metrics(predict(model, st[0]), st[1], st[3])
        r["realistic_test_zero_shot"] = metrics(predict(model, rt[0]), rt[1], rt[3])
        print(f"[contact] {tag} silicone test {r['silicone_test']['pooled']}", flush=True)
        if not args.no_finetune:
            model.load_state_dict(torch.load(ckpt))  # fine-tune from the trained weights, not the calibrated ones
            t = C.Timer()
            ckpt_ft = os.path.join(C.CKPT_DIR, f"contact_{args.model}_{label}_realistic.pt")
            if args.calibrate_only:
                model.load_state_dict(torch.load(ckpt_ft))
                r.update({k: v for k, v in res.get(label, {}).items() if k in ("ft_s", "ft_epochs")})
            else:
                model, log2 = train(model, rtr, None, label, args.epochs, args.lr, args.wd, args.bs, args.ft_minutes,
                                    ckpt_ft, tag + "-ft", select_on_train=True, aug=aug)
                r.update(ft_s=t(), ft_epochs=len(log2))
            # no realistic validation split (paper): the threshold comes from the training frames' crowd labels
            r["threshold_realistic"] = calibrate(model, exact_crops(rtr), rtr[2] if label == "crowd" else rtr[3])
            if label == "crowd" or args.model == "small_cnn":
                out = out.replace(".onnx", "_realistic.onnx")
                export(model, out); r["onnx_realistic"] = out
            r["realistic_test"] = metrics(predict(model, rt[0]), rt[1], rt[3])
            print(f"[contact] {tag} realistic test {r['realistic_test']['pooled']}", flush=True)
        r["log_tail"] = log[-3:]
        res[label] = r
        C.save_json(out_path, res)


if __name__ == "__main__":
    main()
