"""Rewrites a keypoint model's declared input/output spatial dims as dynamic (H, W).

The keypoint network is fully convolutional (padding 1, total stride 8), so it runs on any input
whose sides are multiples of 8; only the exported graph's declared shapes pin it to 270x480, and
ONNX Runtime refuses inputs that differ from declared fixed dims. The runtime's region-of-interest
mode (`[vision.roi]`) runs the same weights on a smaller crop. Weights and nodes are untouched; the
intermediate shape annotations (value_info) are dropped so ONNX Runtime infers them per input.

Checks, on random and constant inputs at 270x480: outputs identical (bitwise) to the original's;
and at the ROI size, outputs of the expected grid.

    python3 models/make_spatial_dynamic.py models/onnx/keypoints.onnx [more.onnx ...]
"""

import sys

import numpy as np
import onnx
import onnxruntime as ort


def make_dynamic(path):
    model = onnx.load(path)
    for tensor in list(model.graph.input) + list(model.graph.output):
        dims = tensor.type.tensor_type.shape.dim
        if len(dims) != 4:
            continue
        dims[2].ClearField("dim_value")
        dims[2].dim_param = "H" if tensor.name in [i.name for i in model.graph.input] else "H8"
        dims[3].ClearField("dim_value")
        dims[3].dim_param = "W" if tensor.name in [i.name for i in model.graph.input] else "W8"
    del model.graph.value_info[:]
    onnx.checker.check_model(model)
    return model


def run(model_bytes, x):
    options = ort.SessionOptions()
    options.intra_op_num_threads = 1
    session = ort.InferenceSession(model_bytes, options, providers=["CPUExecutionProvider"])
    name = session.get_inputs()[0].name
    return session.run(None, {name: x})


def main(paths):
    rng = np.random.default_rng(1234)
    for path in paths:
        original = open(path, "rb").read()
        dynamic = make_dynamic(path).SerializeToString()
        for x in [rng.standard_normal((2, 3, 270, 480), dtype=np.float32), np.full((2, 3, 270, 480), 0.5, np.float32)]:
            for a, b in zip(run(original, x), run(dynamic, x)):
                assert a.shape == b.shape and np.array_equal(a, b), f"{path}: outputs differ at 270x480"
        for h, w in [(144, 256), (136, 240)]:
            outs = run(dynamic, rng.standard_normal((2, 3, h, w), dtype=np.float32))
            grid = [(s + 7) // 8 for s in (h, w)]
            assert [list(o.shape[2:]) for o in outs] == [grid, grid], (path, h, w, [o.shape for o in outs])
        open(path, "wb").write(dynamic)
        print(f"{path}: spatial dims dynamic; 270x480 outputs bitwise identical; ROI sizes give their grid")


if __name__ == "__main__":
    main(sys.argv[1:])
