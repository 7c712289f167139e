"""Torch-free keypoint data cache (downscaled views + keypoints in 480x270 pixels)."""
import os

import numpy as np

import common as C

IN_H, IN_W = 270, 480


def kp_half_res(f, side):
    """(8,3) keypoints in 480x270 input pixels with visibility (0 if not visible or off-image)."""
    k = f["kl"] if side == "left" else f["kr"]
    out = k.copy()
    out[:, 0] /= 2.0
    out[:, 1] /= 2.0
    inside = (out[:, 0] >= 0) & (out[:, 0] < IN_W) & (out[:, 1] >= 0) & (out[:, 1] < IN_H)
    out[:, 2] = np.where(inside & (k[:, 2] > 0.5), 1.0, 0.0)
    return out


def build_cache(suite, splits, max_frames, seed, tag):
    path = os.path.join(C.CACHE_DIR, f"kp_{suite}_{tag}.npz")
    if os.path.exists(path):
        z = np.load(path)
        return z["imgs"], z["kps"]
    frames = [f for f in C.load_suite(suite) if f["split"] in splits and f["left"]]
    rng = np.random.RandomState(seed)
    if len(frames) > max_frames:
        frames = [frames[i] for i in sorted(rng.choice(len(frames), max_frames, replace=False))]
    imgs, kps = [], []
    for f in frames:
        for side in ("left", "right"):
            im = C.downscale2(C.load_rgb(f[side]))
            imgs.append(np.clip(im * 255 + 0.5, 0, 255).astype(np.uint8))
            kps.append(kp_half_res(f, side))
    imgs, kps = np.stack(imgs), np.stack(kps)
    os.makedirs(C.CACHE_DIR, exist_ok=True)
    np.savez(path, imgs=imgs, kps=kps)
    return imgs, kps


