"""End-to-end check with the ONNX models as the runtime uses them: image -> keypoints.onnx -> decoded
keypoints -> (crop on detected keypoint 4 -> contact model) and (32-vector -> position model).
On a seeded sample of test frames per suite; writes results/pipeline.json."""
import argparse
import os
import sys

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import common as C


def sess(path):
    import onnxruntime as ort
    so = ort.SessionOptions(); so.intra_op_num_threads = 1
    return ort.InferenceSession(path, so, providers=["CPUExecutionProvider"])


def decode(h, l):
    n, k, hh, ww = h.shape
    flat = h.reshape(n, k, -1); idx = flat.argmax(-1); iy, ix = idx // ww, idx % ww
    out = np.zeros((n, k, 3), np.float32)
    for b in range(n):
        for j in range(k):
            out[b, j] = (ix[b, j] * 8 + 4 + l[b, 2 * j, iy[b, j], ix[b, j]] * 7.2801,
                         iy[b, j] * 8 + 4 + l[b, 2 * j + 1, iy[b, j], ix[b, j]] * 7.2801,
                         1 / (1 + np.exp(-flat[b, j, idx[b, j]])))
    return out


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--frames", type=int, default=150)
    ap.add_argument("--effnet", default=os.path.join(C.DATA_ROOT, "contact_efficientnet_b3.onnx"))
    args = ap.parse_args()
    import train_contact as TC
    import train_position as TP
    res = {}
    for suite, sfx in (("silicone", ""), ("realistic", "_realistic")):
        fs = [f for f in C.load_suite(suite) if f["split"] == "test" and f["left"]]
        rng = np.random.RandomState(C.SEED)
        fs = [fs[i] for i in sorted(rng.choice(len(fs), min(args.frames, len(fs)), replace=False))]
        kp = sess(os.path.join(C.ONNX_DIR, f"keypoints{sfx}.onnx"))
        contact = {"small_cnn": os.path.join(C.ONNX_DIR, f"contact_small_cnn{sfx}.onnx")}
        eff = args.effnet.replace(".onnx", f"{sfx}.onnx")
        if os.path.exists(eff):
            contact["efficientnet_b3"] = eff
        contact = {k: sess(v) for k, v in contact.items() if os.path.exists(v)}
        pos = {m: sess(os.path.join(C.ONNX_DIR, f"position_{m}{sfx}.onnx")) for m in ("fcn", "gnn")
               if os.path.exists(os.path.join(C.ONNX_DIR, f"position_{m}{sfx}.onnx"))}
        err, kvec_det, kvec_gt, y, demo, gt = [], [], [], [], [], []
        probs = {k: [] for k in contact}
        for f in fs:
            views = [C.load_rgb(f["left"]), C.load_rgb(f["right"])]
            x = np.stack([C.normalise_chw(C.downscale2(v)) for v in views])
            h, l = kp.run(None, {"image": x})
            d = decode(h, l)
            d[:, :, :2] *= 2  # full-frame pixels
            for side, k in zip((0, 1), (f["kl"], f["kr"])):
                v = k[:, 2] > 0.5
                err.append(np.linalg.norm(d[side, v, :2] - k[v, :2], axis=1))
            kvec_det.append(np.concatenate([np.stack([d[s, :, 0] / C.W, d[s, :, 1] / C.H], 1).reshape(-1) for s in (0, 1)]))
            kvec_gt.append(C.keypoint_vector(f)); y.append(f["pos_norm"]); demo.append(f["demo"]); gt.append(f["contact_gt"])
            x0, y0 = C.crop_origin(d[0, 4, 0], d[0, 4, 1])
            crop = views[0][y0:y0 + C.CROP, x0:x0 + C.CROP].astype(np.float32) / 255.0
            cx = C.normalise_chw(crop)[None]
            for k, s in contact.items():
                lg = s.run(None, {"crop": cx})[0][0]
                e = np.exp(lg - lg.max()); probs[k].append(e[1] / e.sum())
        err = np.concatenate(err)
        kd, kg, y, demo, gt = map(np.array, (kvec_det, kvec_gt, y, demo, gt))
        r = dict(frames=len(fs), keypoint_err_px=dict(median=float(np.median(err)), mean=float(err.mean()),
                                                      pck10=float((err < 10).mean()), pck20=float((err < 20).mean())))
        r["contact_detected_kp4"] = {k: TC.metrics(np.array(p), gt)["pooled"] for k, p in probs.items()}
        r["position"] = {}
        for m, s in pos.items():
            pd = s.run(None, {"keypoints": kd.astype(np.float32)})[0]
            pg = s.run(None, {"keypoints": kg.astype(np.float32)})[0]
            r["position"][m] = dict(detected_kp=TP.rmse_table(pd, y, demo), gt_kp=TP.rmse_table(pg, y, demo))
            for t in r["position"][m].values():
                for kk in [k for k in t if k.endswith("_std")]:
                    t.pop(kk)
        res[suite] = r
        print(suite, r, flush=True)
    C.save_json(os.path.join(C.MODELS_DIR, "results", "pipeline.json"), res)


if __name__ == "__main__":
    main()
