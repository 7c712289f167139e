"""Keypoint heatmap model (DeepLabCut-style heatmaps + location refinement), trained from scratch.

Input  image    [N,3,270,480]  (960x540 view, 2x2 area-averaged, [0,1], ImageNet-normalised)
Output heatmaps [N,8,34,60]    logits, stride 8
       locref   [N,16,34,60]   (2k = x offset, 2k+1 = y offset) in units of 7.2801 px
Decode: argmax sigmoid(heatmap) -> (ix, iy); x = ix*8 + 4 + locref_x*7.2801 (480x270 pixels).
"""
import argparse
import os
import sys

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import common as C
from kp_data import kp_half_res, build_cache, IN_H, IN_W

STRIDE = 8
LOCREF_STD = 7.2801
OUT_H, OUT_W = 34, 60
SIGMA_CELLS = 1.0
LOCREF_RADIUS_CELLS = 2.0


def dws(cin, cout, stride=1, dil=1):
    return nn.Sequential(
        nn.Conv2d(cin, cin, 3, stride, padding=dil, dilation=dil, groups=cin, bias=False),
        nn.BatchNorm2d(cin), nn.ReLU(inplace=True),
        nn.Conv2d(cin, cout, 1, bias=False), nn.BatchNorm2d(cout), nn.ReLU(inplace=True))


class KeypointNet(nn.Module):
    def __init__(self, n_kp=8, width=96):
        super().__init__()
        self.features = nn.Sequential(
            nn.Conv2d(3, 24, 3, 2, 1, bias=False), nn.BatchNorm2d(24), nn.ReLU(inplace=True),  # /2
            dws(24, 32, 2),            # /4
            dws(32, 48),
            dws(48, 64, 2),            # /8
            dws(64, width),
            dws(width, width, dil=2),
            dws(width, width, dil=4),
            dws(width, width, dil=8),
            dws(width, width, dil=2),
            dws(width, width))
        self.heat = nn.Conv2d(width, n_kp, 1)
        self.locref = nn.Conv2d(width, 2 * n_kp, 1)
        nn.init.constant_(self.heat.bias, -4.0)

    def forward(self, image):
        f = self.features(image)
        return self.heat(f), self.locref(f)


def make_targets(kps, oh, ow, x_off=0, y_off=0):
    """kps (8,3) in input pixels; crop offset (x_off,y_off) multiple of STRIDE."""
    n = kps.shape[0]
    cx = np.arange(ow, dtype=np.float32) * STRIDE + STRIDE / 2 + x_off
    cy = np.arange(oh, dtype=np.float32) * STRIDE + STRIDE / 2 + y_off
    heat = np.zeros((n, oh, ow), np.float32)
    loc = np.zeros((2 * n, oh, ow), np.float32)
    mask = np.zeros((2 * n, oh, ow), np.float32)
    for k in range(n):
        if kps[k, 2] < 0.5:
            continue
        dx = (kps[k, 0] - cx)[None, :]
        dy = (kps[k, 1] - cy)[:, None]
        d2 = (dx ** 2 + dy ** 2) / (STRIDE ** 2)
        heat[k] = np.exp(-d2 / (2 * SIGMA_CELLS ** 2))
        m = (d2 <= LOCREF_RADIUS_CELLS ** 2).astype(np.float32)
        loc[2 * k] = np.broadcast_to(dx, (oh, ow)) / LOCREF_STD
        loc[2 * k + 1] = np.broadcast_to(dy, (oh, ow)) / LOCREF_STD
        mask[2 * k] = m
        mask[2 * k + 1] = m
    return heat, loc, mask


def decode(heat_logits, locref):
    """numpy decode, heat (N,8,h,w), locref (N,16,h,w) -> (N,8,3) [x, y, score] in input pixels."""
    n, k, h, w = heat_logits.shape
    flat = heat_logits.reshape(n, k, -1)
    idx = flat.argmax(-1)
    iy, ix = idx // w, idx % w
    out = np.zeros((n, k, 3), np.float32)
    for b in range(n):
        for j in range(k):
            lx = locref[b, 2 * j, iy[b, j], ix[b, j]]
            ly = locref[b, 2 * j + 1, iy[b, j], ix[b, j]]
            out[b, j, 0] = ix[b, j] * STRIDE + STRIDE / 2 + lx * LOCREF_STD
            out[b, j, 1] = iy[b, j] * STRIDE + STRIDE / 2 + ly * LOCREF_STD
            out[b, j, 2] = 1 / (1 + np.exp(-flat[b, j, idx[b, j]]))
    return out


MEAN = torch.tensor(C.IMAGENET_MEAN).view(1, 3, 1, 1)
STD = torch.tensor(C.IMAGENET_STD).view(1, 3, 1, 1)


def to_input(u8_nhwc):
    x = torch.from_numpy(u8_nhwc).permute(0, 3, 1, 2).float() / 255.0
    return (x - MEAN) / STD


def batch_iter(imgs, kps, bs, rng, crop_hw=(144, 256), augment=True):
    idx = rng.permutation(len(imgs))
    ch, cw = crop_hw
    for s in range(0, len(idx) - bs + 1, bs):
        xb, hb, lb, mb = [], [], [], []
        for i in idx[s:s + bs]:
            k = kps[i]
            vis = k[:, 2] > 0.5
            if vis.any():  # keep the tool inside the crop most of the time
                cxm, cym = k[vis, 0].mean(), k[vis, 1].mean()
            else:
                cxm, cym = IN_W / 2, IN_H / 2
            x0 = int(np.clip(cxm - cw / 2 + rng.uniform(-80, 80), 0, IN_W - cw)) // STRIDE * STRIDE
            y0 = int(np.clip(cym - ch / 2 + rng.uniform(-50, 50), 0, IN_H - ch)) // STRIDE * STRIDE
            x0 = min(x0, IN_W - cw); y0 = min(y0, IN_H - ch)
            # x0, y0 multiples of 8 so the output grid stays aligned with the full-image grid
            im = imgs[i, y0:y0 + ch, x0:x0 + cw]
            kk = k.copy()
            kk[:, 2] = np.where((k[:, 0] >= x0) & (k[:, 0] < x0 + cw) & (k[:, 1] >= y0) & (k[:, 1] < y0 + ch), k[:, 2], 0)
            oh, ow = (ch + 7) // 8, (cw + 7) // 8
            h, l, m = make_targets(kk, oh, ow, x0, y0)
            xb.append(im); hb.append(h); lb.append(l); mb.append(m)
        x = to_input(np.stack(xb))
        if augment:  # colour jitter: brightness / contrast / per-channel gain, plus noise
            b = x.shape[0]
            gain = 1 + 0.25 * (torch.rand(b, 1, 1, 1) * 2 - 1)
            chan = 1 + 0.08 * (torch.rand(b, 3, 1, 1) * 2 - 1)
            bias = 0.3 * (torch.rand(b, 1, 1, 1) * 2 - 1)
            x = x * gain * chan + bias + 0.05 * torch.randn_like(x)
        yield x, torch.from_numpy(np.stack(hb)), torch.from_numpy(np.stack(lb)), torch.from_numpy(np.stack(mb))


def loss_fn(model, x, h, l, m):
    ph, pl = model(x)
    w = 1.0 + 30.0 * h  # positives are sparse
    lh = F.binary_cross_entropy_with_logits(ph, h, weight=w, reduction="sum") / w.sum() * 10
    ll = (F.smooth_l1_loss(pl, l, reduction="none") * m).sum() / m.sum().clamp(min=1)
    return lh + ll, lh.item(), ll.item()


@torch.no_grad()
def evaluate(model, imgs, kps, bs=16):
    model.eval()
    errs, vis_scores, invis_scores = [], [], []
    for s in range(0, len(imgs), bs):
        x = to_input(imgs[s:s + bs])
        ph, pl = model(x)
        d = decode(ph.numpy(), pl.numpy())
        k = kps[s:s + bs]
        v = k[:, :, 2] > 0.5
        e = np.linalg.norm(d[:, :, :2] - k[:, :, :2], axis=-1) * 2  # full-res pixels
        errs.append(e[v]); vis_scores.append(d[:, :, 2][v]); invis_scores.append(d[:, :, 2][~v])
    e = np.concatenate(errs)
    return dict(median_px=float(np.median(e)), mean_px=float(e.mean()), pck10=float((e < 10).mean()),
                pck20=float((e < 20).mean()), score_visible=float(np.concatenate(vis_scores).mean()),
                score_invisible=float(np.concatenate(invis_scores).mean()) if sum(map(len, invis_scores)) else None)


def export(model, path):
    model.eval()
    x = torch.zeros(2, 3, IN_H, IN_W)
    torch.onnx.export(model, (x,), path, input_names=["image"], output_names=["heatmaps", "locref"],
                      dynamic_axes={"image": {0: "N"}, "heatmaps": {0: "N"}, "locref": {0: "N"}},
                      opset_version=17, dynamo=False)


def train(model, imgs, kps, vimgs, vkps, minutes, lr, bs, log, ckpt):
    opt = torch.optim.AdamW(model.parameters(), lr=lr, weight_decay=1e-4)
    rng = np.random.RandomState(C.SEED)
    t = C.Timer(); best = None; ep = 0
    est_steps = None
    while t() < minutes * 60:
        model.train()
        tot = []
        for x, h, l, m in batch_iter(imgs, kps, bs, rng):
            loss, a, b = loss_fn(model, x, h, l, m)
            opt.zero_grad(); loss.backward(); opt.step()
            tot.append((a, b))
            if len(tot) % 20 == 0:
                print(f"[kp]   step {len(tot)} t={t():.0f}s heat={np.mean(tot[-20:], 0)}", flush=True)
            if t() > minutes * 60:
                break
        ep += 1
        r = evaluate(model, vimgs, vkps)
        a, b = np.mean(tot, 0)
        print(f"[kp] ep {ep} t={t():.0f}s heat={a:.4f} loc={b:.4f} val={r}", flush=True)
        log.append(dict(epoch=ep, t=t(), heat=float(a), loc=float(b), **r))
        if best is None or r["mean_px"] < best:
            best = r["mean_px"]; torch.save(model.state_dict(), ckpt)
        # cosine-ish decay by wall time
        for g in opt.param_groups:
            g["lr"] = lr * max(0.05, 0.5 * (1 + np.cos(np.pi * min(1.0, t() / (minutes * 60)))))
    model.load_state_dict(torch.load(ckpt))
    return model


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--minutes", type=float, default=12)
    ap.add_argument("--ft-minutes", type=float, default=3)
    ap.add_argument("--max-frames", type=int, default=700)
    ap.add_argument("--bs", type=int, default=12)
    ap.add_argument("--init", default=None, help="continue from this state_dict (e.g. a previous keypoints.pt)")
    ap.add_argument("--lr", type=float, default=2e-3)
    args = ap.parse_args()
    C.seed_all()
    os.makedirs(C.CKPT_DIR, exist_ok=True); os.makedirs(C.ONNX_DIR, exist_ok=True)
    t = C.Timer()
    imgs, kps = build_cache("silicone", ("train",), args.max_frames, C.SEED, "train")
    vimgs, vkps = build_cache("silicone", ("validation",), 60, C.SEED, "val")
    print(f"[kp] cache: train {imgs.shape} val {vimgs.shape} ({t():.0f}s)", flush=True)
    model = KeypointNet()
    if args.init:
        model.load_state_dict(torch.load(args.init))
        print("[kp] initialised from", args.init, flush=True)
    print("[kp] params", sum(p.numel() for p in model.parameters()), flush=True)
    log = []
    model = train(model, imgs, kps, vimgs, vkps, args.minutes, args.lr, args.bs, log,
                  os.path.join(C.CKPT_DIR, "keypoints.pt"))
    export(model, os.path.join(C.ONNX_DIR, "keypoints.onnx"))
    res = dict(silicone_val=evaluate(model, vimgs, vkps), train_log=log)
    print("[kp] exported keypoints.onnx", res["silicone_val"], flush=True)
    # fine-tune on 90 realistic training images (45 stereo pairs), as the paper fine-tunes DeepLabCut
    if args.ft_minutes > 0 and os.path.isdir(os.path.join(C.DATA_ROOT, "realistic")):
        rimgs, rkps = build_cache("realistic", ("train",), 45, C.SEED, "train")
        timgs, tkps = build_cache("realistic", ("test",), 40, C.SEED, "testsample")
        res["realistic_test_before_ft"] = evaluate(model, timgs, tkps)
        log2 = []
        model = train(model, rimgs, rkps, rimgs, rkps, args.ft_minutes, 5e-4, args.bs, log2,
                      os.path.join(C.CKPT_DIR, "keypoints_realistic.pt"))
        export(model, os.path.join(C.ONNX_DIR, "keypoints_realistic.onnx"))
        res["realistic_test_after_ft"] = evaluate(model, timgs, tkps)
        res["ft_log"] = log2
        print("[kp] exported keypoints_realistic.onnx", res["realistic_test_before_ft"], res["realistic_test_after_ft"], flush=True)
    res["wall_s"] = t()
    C.save_json(os.path.join(C.MODELS_DIR, "results", "keypoints.json"), res)


if __name__ == "__main__":
    main()
