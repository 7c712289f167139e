"""Re-score a contact ONNX model on a suite's cached test crops (writes into results/contact_<model>.json)."""
import json
import os
import sys

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import common as C
import train_contact as TC


def score(onnx_path, suite):
    import onnxruntime as ort
    so = ort.SessionOptions(); so.intra_op_num_threads = 1
    s = ort.InferenceSession(onnx_path, so, providers=["CPUExecutionProvider"])
    crops, gt, _, demo, _ = TC.cache_crops(suite, "test")
    p = []
    for i in range(0, len(crops), 32):
        lg = s.run(None, {"crop": TC.norm(crops[i:i + 32]).numpy()})[0]
        e = np.exp(lg - lg.max(1, keepdims=True)); p.append(e[:, 1] / e.sum(1))
    return TC.metrics(np.concatenate(p), gt, demo)


if __name__ == "__main__":
    model, label, key, onnx_path, suite = sys.argv[1:6]
    path = os.path.join(C.MODELS_DIR, "results", f"contact_{model}.json")
    res = json.load(open(path))
    res[label][key] = score(onnx_path, suite)
    C.save_json(path, res)
    print(model, label, key, res[label][key])
