"""Quantised variants of the keypoint and contact models with onnxruntime's own tools (no torch).

    haptics dataset export --suite silicone --demos 1,2,3 --out DIR     # training demos only
    python3 models/quantize.py DIR [--out models/onnx] [--frames 120]

Writes, next to the fp32 models:
  keypoints_int8.onnx          static int8, QDQ, per-channel weights, calibrated (MinMax) on both views
                               of DIR's frames downscaled as the runtime does (270x480) and on 144x256
                               regions of them (the region of interest), so both input sizes are covered
  contact_small_cnn_int8.onnx  the same on 234x234 left-view crops at the labelled keypoint 4
  keypoints_fp16.onnx, contact_small_cnn_fp16.onnx
                               fp16 weights and activations, float32 inputs and outputs (keep_io_types)
and prints ONNX Runtime's median CPU time per run of each at 1 intra-op thread against its fp32 model
(the calling thread's CPU time, runs interleaved: on a shared machine wall time measures the other
jobs more than the model). Accuracy is measured through the Rust pipeline
(`haptics eval --contact vision` with `[vision.models.*] file` pointed at a variant), not here.

Calibration uses only the frames of DIR: export training or validation demonstrations, never test ones.
"""
import argparse
import csv
import os
import sys
import tempfile
import time

import numpy as np
import onnx
import onnxruntime as ort
from onnxruntime.quantization import (CalibrationDataReader, CalibrationMethod, QuantFormat, QuantType,
                                      quantize_static)
from onnxruntime.quantization.shape_inference import quant_pre_process

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import common as C  # noqa: E402


def frames(root, limit):
    """(left path, right path, (u4, v4) of the left view or None) per labelled frame, spread over demos."""
    rows = []
    for d in sorted(x for x in os.listdir(root) if x.startswith("demo_")):
        for r in csv.DictReader(open(os.path.join(root, d, "frames.csv"))):
            if not r["left_image"]:
                continue
            kp4 = None
            if r["kp_left_4_visible"] == "1":
                kp4 = (float(r["kp_left_4_u_px"]), float(r["kp_left_4_v_px"]))
            rows.append((os.path.join(root, d, r["left_image"]), os.path.join(root, d, r["right_image"]), kp4))
    if not rows:
        sys.exit(f"{root}: no labelled frames with images (a `haptics dataset export` directory?)")
    step = max(1, len(rows) // limit)
    return rows[::step][:limit]


class Feed(CalibrationDataReader):
    def __init__(self, name, batches):
        self.name, self.it = name, iter(batches)

    def get_next(self):
        x = next(self.it, None)
        return None if x is None else {self.name: x}


def keypoint_inputs(rows, rng):
    out = []
    for left, right, _ in rows:
        views = [C.normalise_chw(C.downscale2(C.load_rgb(p))) for p in (left, right)]
        full = np.stack(views)
        out.append(full)
        # A region of interest as the runtime cuts it: origins on multiples of 8 model pixels.
        y0, x0 = 8 * rng.integers(0, (270 - 144) // 8 + 1), 8 * rng.integers(0, (480 - 256) // 8 + 1)
        out.append(np.ascontiguousarray(full[:, :, y0:y0 + 144, x0:x0 + 256]))
    return out


def contact_inputs(rows):
    out = []
    for left, _, kp4 in rows:
        if kp4 is None:
            continue
        img = C.load_rgb(left)
        x0, y0 = C.crop_origin(*kp4)
        crop = img[y0:y0 + C.CROP, x0:x0 + C.CROP].astype(np.float32) / 255.0
        out.append(C.normalise_chw(crop)[None])
    return out


def int8(src, dst, name, batches):
    with tempfile.TemporaryDirectory() as tmp:
        pre = os.path.join(tmp, "pre.onnx")
        quant_pre_process(src, pre, skip_symbolic_shape=True)
        quantize_static(pre, dst, Feed(name, batches), quant_format=QuantFormat.QDQ, per_channel=True,
                        activation_type=QuantType.QUInt8, weight_type=QuantType.QInt8,
                        calibrate_method=CalibrationMethod.MinMax)


def fp16(src, dst):
    from onnxruntime.transformers.float16 import convert_float_to_float16
    model = convert_float_to_float16(onnx.load(src), keep_io_types=True)
    onnx.save(model, dst)


def median_ms(paths, name, x, n):
    """Median thread CPU ms per run of each model, runs interleaved round-robin, at one intra-op thread
    (which is the calling thread: all of the model's work is on it)."""
    sessions = []
    for p in paths:
        o = ort.SessionOptions()
        o.intra_op_num_threads = 1
        o.inter_op_num_threads = 1
        o.add_session_config_entry("session.intra_op.allow_spinning", "0")
        sessions.append(ort.InferenceSession(p, o, providers=["CPUExecutionProvider"]))
    times = [[] for _ in sessions]
    for s in sessions:
        s.run(None, {name: x})
    for _ in range(n):
        for s, t in zip(sessions, times):
            t0 = time.thread_time()
            s.run(None, {name: x})
            t.append(time.thread_time() - t0)
    return [1e3 * float(np.median(t)) for t in times]


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("data", help="a `haptics dataset export` directory (training/validation demos)")
    ap.add_argument("--out", default=C.ONNX_DIR)
    ap.add_argument("--frames", type=int, default=120, help="calibration frames")
    ap.add_argument("--timing-runs", type=int, default=50)
    a = ap.parse_args()
    rng = np.random.default_rng(C.SEED)
    rows = frames(a.data, a.frames)
    models = [
        ("keypoints", "image", keypoint_inputs(rows, rng)),
        ("contact_small_cnn", "crop", contact_inputs(rows)),
    ]
    for stem, name, batches in models:
        src = os.path.join(C.ONNX_DIR, stem + ".onnx")
        outs = {kind: os.path.join(a.out, f"{stem}_{kind}.onnx") for kind in ("int8", "fp16")}
        print(f"{stem}: calibrating int8 on {len(batches)} inputs", flush=True)
        int8(src, outs["int8"], name, list(batches))
        fp16(src, outs["fp16"])
        x = batches[0]
        ms = median_ms([src, outs["int8"], outs["fp16"]], name, x, a.timing_runs)
        sizes = [os.path.getsize(p) for p in (src, outs["int8"], outs["fp16"])]
        ref = [o for o in ort.InferenceSession(src, providers=["CPUExecutionProvider"]).run(None, {name: x})]
        for kind in ("int8", "fp16"):
            got = ort.InferenceSession(outs[kind], providers=["CPUExecutionProvider"]).run(None, {name: x})
            diff = max(float(np.max(np.abs(g - r))) for g, r in zip(got, ref))
            print(f"  {kind}: {outs[kind]} ({os.path.getsize(outs[kind]) / 1e3:.0f} kB), max |diff| vs fp32 "
                  f"on a calibration input {diff:.4f}")
        print(f"  median CPU ms at 1 thread, input {list(x.shape)}: fp32 {ms[0]:.2f}, int8 {ms[1]:.2f}, fp16 {ms[2]:.2f}"
              f" (sizes {sizes[0] // 1000} / {sizes[1] // 1000} / {sizes[2] // 1000} kB)", flush=True)


if __name__ == "__main__":
    main()
