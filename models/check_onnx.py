"""Parity (PyTorch vs ONNX Runtime) and ONNX Runtime latency for every exported model.

Writes models/parity.json and models/results/latency.json.
"""
import argparse
import os
import sys
import time

import numpy as np
import torch

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import common as C
import train_contact as TC
import train_keypoints as TK
import train_position as TP


def specs(effnet_path):
    ck = C.CKPT_DIR
    s = [
        ("keypoints.onnx", TK.KeypointNet, "keypoints.pt", "image", (2, 3, 270, 480)),
        ("keypoints_realistic.onnx", TK.KeypointNet, "keypoints_realistic.pt", "image", (2, 3, 270, 480)),
        ("contact_small_cnn.onnx", TC.SmallCNN, "contact_small_cnn_crowd.pt", "crop", (1, 3, 234, 234)),
        ("contact_small_cnn_realistic.onnx", TC.SmallCNN, "contact_small_cnn_crowd_realistic.pt", "crop", (1, 3, 234, 234)),
        ("contact_small_cnn_gt.onnx", TC.SmallCNN, "contact_small_cnn_gt.pt", "crop", (1, 3, 234, 234)),
        ("contact_small_cnn_gt_realistic.onnx", TC.SmallCNN, "contact_small_cnn_gt_realistic.pt", "crop", (1, 3, 234, 234)),
        ("position_fcn.onnx", TP.FCN, "position_fcn.pt", "keypoints", (1, 32)),
        ("position_fcn_realistic.onnx", TP.FCN, "position_fcn_realistic.pt", "keypoints", (1, 32)),
        ("position_gnn.onnx", TP.GNN, "position_gnn.pt", "keypoints", (1, 32)),
        ("position_gnn_realistic.onnx", TP.GNN, "position_gnn_realistic.pt", "keypoints", (1, 32)),
    ]
    out = [(os.path.join(C.ONNX_DIR, a), b, os.path.join(ck, c), d, e) for a, b, c, d, e in s]
    out.append((effnet_path, TC.efficientnet_b3, os.path.join(ck, "contact_efficientnet_b3_crowd.pt"), "crop", (1, 3, 234, 234)))
    out.append((effnet_path.replace(".onnx", "_realistic.onnx"), TC.efficientnet_b3,
                os.path.join(ck, "contact_efficientnet_b3_crowd_realistic.pt"), "crop", (1, 3, 234, 234)))
    return out


def sample_inputs(name, shape, rng):
    if name == "keypoints":
        sil = [f for f in C.load_suite("silicone") if f["split"] == "test"]
        xs = [C.keypoint_vector(sil[i])[None] for i in rng.choice(len(sil), 4, replace=False)]
        return xs + [rng.uniform(0, 1, shape).astype(np.float32)]
    xs = [rng.standard_normal(shape).astype(np.float32) for _ in range(2)]
    if name == "crop":
        z = np.load(os.path.join(C.CACHE_DIR, "contact_crops_silicone_test.npz"))
        for i in rng.choice(len(z["crops"]), 3, replace=False):
            xs.append(TC.norm(z["crops"][i:i + 1]).numpy())
    if name == "image":
        z = np.load(os.path.join(C.CACHE_DIR, "kp_silicone_val.npz"))
        for i in range(0, 6, 2):
            xs.append(TK.to_input(z["imgs"][i:i + 2]).numpy())
    return xs


def latency(path, name, shape, threads, n=200):
    import onnxruntime as ort
    so = ort.SessionOptions()
    so.intra_op_num_threads = threads
    so.inter_op_num_threads = 1
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    sess = ort.InferenceSession(path, so, providers=["CPUExecutionProvider"])
    x = np.random.RandomState(0).standard_normal(shape).astype(np.float32)
    for _ in range(10):
        sess.run(None, {name: x})
    ts = []
    for _ in range(n):
        t = time.perf_counter(); sess.run(None, {name: x}); ts.append(time.perf_counter() - t)
    ts = np.array(ts) * 1e3
    return dict(median_ms=float(np.median(ts)), p99_ms=float(np.percentile(ts, 99)))


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--effnet", default=os.path.join(C.DATA_ROOT, "contact_efficientnet_b3.onnx"))
    ap.add_argument("--no-latency", action="store_true")
    args = ap.parse_args()
    import onnxruntime as ort
    torch.set_num_threads(2)
    rng = np.random.RandomState(C.SEED)
    parity, lat = {}, {}
    for path, cls, ckpt, iname, shape in specs(args.effnet):
        if not (os.path.exists(path) and os.path.exists(ckpt)):
            print("skip (missing)", path); continue
        model = cls(); model.load_state_dict(torch.load(ckpt)); model.eval()
        key = os.path.basename(path)
        if key.startswith("contact_"):
            # the export carries the calibrated decision threshold; fold the same into the reference
            name = "efficientnet_b3" if "efficientnet_b3" in key else "small_cnn"
            t = TC.folded_threshold(name, "gt" if "_gt" in key else "crowd", "realistic" if "realistic" in key else "silicone")
            if t is not None:
                TC.fold_threshold(model, t)
        sess = ort.InferenceSession(path, providers=["CPUExecutionProvider"])
        onames = [o.name for o in sess.get_outputs()]
        diffs = {o: 0.0 for o in onames}
        rel = {o: 0.0 for o in onames}
        for x in sample_inputs(iname, shape, rng):
            with torch.no_grad():
                ref = model(torch.from_numpy(x))
            ref = ref if isinstance(ref, tuple) else (ref,)
            got = sess.run(None, {iname: x})
            for o, r, g in zip(onames, ref, got):
                assert r.shape == g.shape, (path, r.shape, g.shape)
                d = float(np.abs(r.numpy() - g).max())
                diffs[o] = max(diffs[o], d)
                rel[o] = max(rel[o], d / (float(np.abs(r.numpy()).max()) + 1e-12))
        io = dict(inputs={i.name: i.shape for i in sess.get_inputs()}, outputs={o.name: o.shape for o in sess.get_outputs()})
        parity[key] = dict(max_abs_diff=diffs, max_rel_diff=rel, io=io, size_bytes=os.path.getsize(path),
                           ok=all(v < 1e-3 for v in rel.values()))
        print(key, parity[key], flush=True)
        if not args.no_latency:
            lat[key] = {f"threads_{t}": latency(path, iname, shape, t, n=60 if "efficientnet" in key else 300) for t in (1, 2)}
            lat[key]["input_shape"] = list(shape)
            print(key, lat[key], flush=True)
    C.save_json(os.path.join(C.MODELS_DIR, "parity.json"), dict(onnxruntime=ort.__version__, torch=torch.__version__, models=parity))
    if lat:
        C.save_json(os.path.join(C.MODELS_DIR, "results", "latency.json"), lat)


if __name__ == "__main__":
    main()
