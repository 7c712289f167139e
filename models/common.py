"""Shared helpers for the vision training pipeline (data loading, seeding, normalisation, crops).

Everything here is plain numpy/PIL/torch; no code from other repositories.
"""
import csv
import json
import os
import random
import time

import numpy as np

DATA_ROOT = os.environ.get("HAPTICS_DATA", "/work/data")
MODELS_DIR = os.path.dirname(os.path.abspath(__file__))
ONNX_DIR = os.path.join(MODELS_DIR, "onnx")
CACHE_DIR = os.environ.get("HAPTICS_CACHE", os.path.join(DATA_ROOT, "cache"))
CKPT_DIR = os.environ.get("HAPTICS_CKPT", os.path.join(DATA_ROOT, "checkpoints"))

IMAGENET_MEAN = np.array([0.485, 0.456, 0.406], dtype=np.float32)
IMAGENET_STD = np.array([0.229, 0.224, 0.225], dtype=np.float32)
W, H = 960, 540
CROP = 234
N_KP = 8
SEED = 1234


def seed_all(seed=SEED):
    import torch
    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)
    torch.set_num_threads(int(os.environ.get("TORCH_THREADS", "2")))


def _f(x):
    return float(x) if x != "" else float("nan")


def load_suite(suite):
    """Return a list of dicts (one per frame, all demos) with numpy-friendly fields."""
    root = os.path.join(DATA_ROOT, suite)
    frames = []
    demos = sorted(d for d in os.listdir(root) if d.startswith("demo_"))
    for d in demos:
        rows = list(csv.DictReader(open(os.path.join(root, d, "frames.csv"))))
        for r in rows:
            kl = np.array([[_f(r[f"kp_left_{i}_u_px"]), _f(r[f"kp_left_{i}_v_px"]), _f(r[f"kp_left_{i}_visible"])] for i in range(N_KP)], dtype=np.float32)
            kr = np.array([[_f(r[f"kp_right_{i}_u_px"]), _f(r[f"kp_right_{i}_v_px"]), _f(r[f"kp_right_{i}_visible"])] for i in range(N_KP)], dtype=np.float32)
            frames.append(dict(
                demo=d, frame=int(r["frame"]), split=r["split"], viewpoint=r["viewpoint"],
                contact_gt=int(r["contact_gt"]), crowd=_f(r["crowd_label"]),
                position_label=int(r["position_label"] or 0),
                tip=np.array([_f(r["tip_x_m"]), _f(r["tip_y_m"]), _f(r["tip_z_m"])], dtype=np.float64),
                left=os.path.join(root, d, r["left_image"]) if r["left_image"] else None,
                right=os.path.join(root, d, r["right_image"]) if r["right_image"] else None,
                kl=kl, kr=kr))
    # paper Eq. 4: per-demonstration min-max normalisation of the tip position
    by_demo = {}
    for f in frames:
        by_demo.setdefault(f["demo"], []).append(f["tip"])
    rng = {d: (np.min(v, 0), np.max(v, 0)) for d, v in by_demo.items()}
    for f in frames:
        lo, hi = rng[f["demo"]]
        f["pos_norm"] = ((f["tip"] - lo) / np.maximum(hi - lo, 1e-12)).astype(np.float32)
    return frames


def keypoint_vector(f):
    """[32] = left 0..7 then right 0..7, each (u/960, v/540)."""
    return np.concatenate([
        np.stack([f["kl"][:, 0] / W, f["kl"][:, 1] / H], 1).reshape(-1),
        np.stack([f["kr"][:, 0] / W, f["kr"][:, 1] / H], 1).reshape(-1)]).astype(np.float32)


def load_rgb(path):
    from PIL import Image
    return np.asarray(Image.open(path).convert("RGB"))


def downscale2(img):
    """960x540 -> 480x270 by 2x2 area averaging (uint8 HWC in, float32 [0,1] HWC out)."""
    x = img.astype(np.float32)
    x = 0.25 * (x[0::2, 0::2] + x[1::2, 0::2] + x[0::2, 1::2] + x[1::2, 1::2])
    return x / 255.0


def normalise_chw(x01_hwc):
    return ((x01_hwc - IMAGENET_MEAN) / IMAGENET_STD).transpose(2, 0, 1).astype(np.float32)


def crop_origin(cu, cv, size=CROP, w=W, h=H):
    """Top-left of a size x size crop centred on (cu, cv), clamped inside the image.

    The runtime does the same: x0 = clamp(floor(cu + 0.5) - size/2, 0, w - size) (same for y)."""
    x0 = int(np.floor(cu + 0.5)) - size // 2
    y0 = int(np.floor(cv + 0.5)) - size // 2
    x0 = min(max(x0, 0), w - size)
    y0 = min(max(y0, 0), h - size)
    return x0, y0


class Timer:
    def __init__(self):
        self.t0 = time.time()

    def __call__(self):
        return time.time() - self.t0


def save_json(path, obj):
    os.makedirs(os.path.dirname(path), exist_ok=True)
    with open(path, "w") as fh:
        json.dump(obj, fh, indent=2, sort_keys=True)
