"""Normalised end-effector position estimators from 16 stereo keypoints: the paper's FCN and GNN.

Input  keypoints [N,32] = left 0..7 then right 0..7, each (u/960, v/540)
Output position  [N,3]  tip position min-max normalised per demonstration (paper Eq. 4)
"""
import argparse
import json
import os
import sys

import numpy as np
import torch
import torch.nn as nn

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import common as C

EDGES_IN_VIEW = [(0, 1), (0, 2), (1, 3), (2, 3), (3, 4), (3, 5), (4, 6), (5, 7)]


def adjacency():
    """Row-normalised (mean aggregation) adjacency over 16 nodes, undirected edges, no self loops."""
    a = np.zeros((16, 16), np.float32)
    for off in (0, 8):
        for i, j in EDGES_IN_VIEW:
            a[i + off, j + off] = a[j + off, i + off] = 1
    for i in range(8):
        a[i, i + 8] = a[i + 8, i] = 1
    return a / a.sum(1, keepdims=True)


class InputNorm(nn.Module):
    """Constant per-coordinate standardisation (mean/std of the silicone training keypoints), part of the model
    so that the ONNX interface stays keypoints = (u/960, v/540)."""

    def __init__(self):
        super().__init__()
        self.register_buffer("mean", torch.full((32,), 0.5))
        self.register_buffer("std", torch.full((32,), 0.1))

    def set(self, x):
        self.mean.copy_(torch.from_numpy(x.mean(0)))
        self.std.copy_(torch.from_numpy(np.maximum(x.std(0), 1e-3)))

    def forward(self, x):
        return (x - self.mean) / self.std


class FCN(nn.Module):
    """Two sub-networks (one per view), each 4 FC layers of 16 units with ReLU; fused 32 -> 3."""

    def __init__(self):
        super().__init__()
        self.norm = InputNorm()
        def sub():
            return nn.Sequential(nn.Linear(16, 16), nn.ReLU(), nn.Linear(16, 16), nn.ReLU(),
                                 nn.Linear(16, 16), nn.ReLU(), nn.Linear(16, 16), nn.ReLU())
        self.left, self.right = sub(), sub()
        self.fuse = nn.Linear(32, 3)

    def forward(self, keypoints):
        k = self.norm(keypoints)
        return self.fuse(torch.cat([self.left(k[:, :16]), self.right(k[:, 16:])], 1))


class SAGE(nn.Module):
    """GraphSAGE with mean aggregation: h_i' = W_s h_i + W_n mean_{j in N(i)} h_j + b."""

    def __init__(self, cin, cout):
        super().__init__()
        self.lin_self = nn.Linear(cin, cout)
        self.lin_neigh = nn.Linear(cin, cout, bias=False)

    def forward(self, h, adj):
        return self.lin_self(h) + self.lin_neigh(torch.matmul(adj, h))


class GNN(nn.Module):
    """Node features one-hot(16) + (u, v) built inside; SAGE(512) - FC(512) - SAGE(512), mean readout -> 3."""

    def __init__(self, hidden=512):
        super().__init__()
        self.register_buffer("adj", torch.from_numpy(adjacency()))
        self.register_buffer("onehot", torch.eye(16))
        self.norm = InputNorm()
        self.sage1 = SAGE(18, hidden)
        self.fc = nn.Linear(hidden, hidden)
        self.sage2 = SAGE(hidden, hidden)
        self.out = nn.Linear(hidden, 3)
        self.act = nn.ReLU()

    def forward(self, keypoints):
        n = keypoints.shape[0]
        uv = self.norm(keypoints).reshape(n, 16, 2)
        h = torch.cat([self.onehot.unsqueeze(0).expand(n, 16, 16), uv], 2)
        h = self.act(self.sage1(h, self.adj))
        h = self.act(self.fc(h))
        h = self.act(self.sage2(h, self.adj))
        return self.out(h.mean(1))


def arrays(frames, only_position_label=False):
    fs = [f for f in frames if (f["position_label"] == 1 or not only_position_label)]
    x = np.stack([C.keypoint_vector(f) for f in fs])
    y = np.stack([f["pos_norm"] for f in fs])
    demo = np.array([f["demo"] for f in fs])
    vis = np.stack([np.concatenate([f["kl"][:, 2], f["kr"][:, 2]]) for f in fs]) > 0.5
    arrays.vis = vis  # [N,16] visibility of the last call (used by training)
    arrays.viewpoint = np.array([int(f["viewpoint"]) for f in fs])  # [N] of the last call
    return x, y, demo


def rmse_table(pred, y, demo):
    """Per-demonstration RMSE per axis, then mean +- std over demos; overall = mean of the 3 axes (as the paper's table)."""
    per = []
    for d in np.unique(demo):
        m = demo == d
        per.append(np.sqrt(((pred[m] - y[m]) ** 2).mean(0)))
    per = np.array(per)
    ov = per.mean(1)
    pooled = np.sqrt(((pred - y) ** 2).mean(0))
    return dict(overall=float(ov.mean()), overall_std=float(ov.std()),
                x=float(per[:, 0].mean()), y=float(per[:, 1].mean()), z=float(per[:, 2].mean()),
                x_std=float(per[:, 0].std()), y_std=float(per[:, 1].std()), z_std=float(per[:, 2].std()),
                pooled_xyz=[float(v) for v in pooled], n_frames=int(len(y)), n_demos=int(len(per)))


@torch.no_grad()
def predict(model, x):
    model.eval()
    return model(torch.from_numpy(x)).numpy()


def train(model, x, y, xv, yv, epochs, lr, wd, bs, minutes, noise, ckpt, tag, vis=None):
    """noise = (common_px, own_px): Gaussian detector error on every keypoint, one part shared by the keypoint's
    left and right detections and one per view. The detector's errors are strongly correlated between the views
    (measured: L/R correlation 0.8 in u and v, median |error| 2.4 px per coordinate, median |disparity error|
    1.6 px), and independent noise of the same size would drown the disparity that carries the depth.
    vis [N,16]: keypoints marked invisible are replaced by uniform random image positions in every batch
    (a heatmap detector returns an arbitrary location for a keypoint it cannot see, e.g. 0 and 1 are never
    visible in the silicone suite), so the estimator learns not to rely on them."""
    opt = torch.optim.Adam(model.parameters(), lr=lr, weight_decay=wd)
    g = torch.Generator().manual_seed(C.SEED)
    xt, yt = torch.from_numpy(x), torch.from_numpy(y)
    vt = torch.from_numpy(vis) if vis is not None else None
    common_px, own_px = noise
    to_unit = torch.tensor([1 / C.W, 1 / C.H] * 16)
    t = C.Timer(); best = None; log = []
    for ep in range(epochs):
        model.train()
        perm = torch.randperm(len(xt), generator=g)
        tl = []
        for s in range(0, len(perm), bs):
            i = perm[s:s + bs]
            shared = torch.randn(len(i), 16, generator=g).repeat(1, 2) * common_px  # same for left and right
            xb = xt[i] + (shared + torch.randn(len(i), 32, generator=g) * own_px) * to_unit
            if vis is not None:
                inv = ~vt[i]
                inv = torch.stack([inv, inv], 2).reshape(len(i), 32)
                xb = torch.where(inv, torch.rand(len(i), 32, generator=g), xb)
            loss = ((model(xb) - yt[i]) ** 2).mean()
            opt.zero_grad(); loss.backward(); opt.step()
            tl.append(loss.item())
        pv = predict(model, xv)
        vl = float(((pv - yv) ** 2).mean())
        log.append(dict(epoch=ep + 1, t=t(), train_mse=float(np.mean(tl)), sel_mse=vl))
        if best is None or vl < best:
            best = vl; torch.save(model.state_dict(), ckpt)
        if ep % 10 == 0 or ep == epochs - 1:
            print(f"[{tag}] ep {ep + 1} t={t():.0f}s train={np.mean(tl):.5f} sel={vl:.5f}", flush=True)
        if t() > minutes * 60:
            print(f"[{tag}] time budget reached after {ep + 1} epochs", flush=True)
            break
    model.load_state_dict(torch.load(ckpt))
    return model, log


def export(model, path):
    model.eval()
    torch.onnx.export(model, (torch.zeros(1, 32),), path, input_names=["keypoints"], output_names=["position"],
                      dynamic_axes={"keypoints": {0: "N"}, "position": {0: "N"}}, opset_version=17, dynamo=False)


# paper hyper-parameters: FCN lr 1e-4, L2 1e-4, 200 epochs, bs 32; GNN lr 1e-3, L2 1e-4, 200 epochs, bs 512
CFG = dict(fcn=dict(cls=FCN, lr=1e-3, wd=1e-4, bs=32, epochs=200),
           gnn=dict(cls=GNN, lr=1e-3, wd=1e-4, bs=512, epochs=200))


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--models", default="fcn,gnn")
    ap.add_argument("--minutes", type=float, default=4, help="wall-time cap per training run")
    ap.add_argument("--noise-common-px", type=float, default=3.0,
                    help="Gaussian detector error shared by a keypoint's left and right detections (px)")
    ap.add_argument("--noise-px", type=float, default=1.2, help="Gaussian detector error of each view on its own (px)")
    ap.add_argument("--no-invisible-corruption", action="store_true")
    ap.add_argument("--wd", type=float, default=None, help="L2 (Adam weight decay); default: the paper's 1e-4")
    args = ap.parse_args()
    os.makedirs(C.CKPT_DIR, exist_ok=True); os.makedirs(C.ONNX_DIR, exist_ok=True)
    sil = C.load_suite("silicone")
    real = C.load_suite("realistic")
    x, y, _ = arrays([f for f in sil if f["split"] == "train"]); vis = arrays.vis
    xv, yv, _ = arrays([f for f in sil if f["split"] == "validation"])
    xs, ys, ds = arrays([f for f in sil if f["split"] == "test"])
    # The silicone test set mixes the training viewpoints with unseen ones (paper protocol): reported apart too.
    seen = np.isin(arrays.viewpoint, sorted({int(f["viewpoint"]) for f in sil if f["split"] == "train"}))
    xr, yr, _ = arrays([f for f in real if f["split"] == "train"], only_position_label=True); visr = arrays.vis  # paper: /10
    xrt, yrt, drt = arrays([f for f in real if f["split"] == "test"])
    print(f"[pos] silicone train {len(x)} val {len(xv)} test {len(xs)}; realistic ft-train {len(xr)} test {len(xrt)}", flush=True)
    out_path = os.path.join(C.MODELS_DIR, "results", "position.json")
    for name in args.models.split(","):
        cfg = dict(CFG[name])
        if args.wd is not None:
            cfg["wd"] = args.wd
        C.seed_all()
        t = C.Timer()
        model = cfg["cls"]()
        model.norm.set(x)
        model, log = train(model, x, y, xv, yv, cfg["epochs"], cfg["lr"], cfg["wd"], cfg["bs"], args.minutes,
                           (args.noise_common_px, args.noise_px), os.path.join(C.CKPT_DIR, f"position_{name}.pt"), name,
                           vis=None if args.no_invisible_corruption else vis)
        t_sil = t()
        export(model, os.path.join(C.ONNX_DIR, f"position_{name}.onnx"))
        r = dict(params=sum(p.numel() for p in model.parameters()), train_s_silicone=t_sil,
                 epochs_silicone=len(log), silicone_test=rmse_table(predict(model, xs), ys, ds),
                 silicone_test_seen_viewpoints=rmse_table(predict(model, xs[seen]), ys[seen], ds[seen]),
                 silicone_test_unseen_viewpoints=rmse_table(predict(model, xs[~seen]), ys[~seen], ds[~seen]),
                 realistic_test_zero_shot=rmse_table(predict(model, xrt), yrt, drt))
        # fine-tune on realistic training data with the same hyper-parameters; model chosen on training loss
        t = C.Timer()
        model, log2 = train(model, xr, yr, xr, yr, cfg["epochs"], cfg["lr"], cfg["wd"], cfg["bs"], args.minutes,
                            (args.noise_common_px, args.noise_px), os.path.join(C.CKPT_DIR, f"position_{name}_realistic.pt"), name + "-ft",
                            vis=None if args.no_invisible_corruption else visr)
        export(model, os.path.join(C.ONNX_DIR, f"position_{name}_realistic.onnx"))
        r.update(train_s_realistic_ft=t(), epochs_realistic_ft=len(log2),
                 realistic_test=rmse_table(predict(model, xrt), yrt, drt), log=log[-3:], ft_log=log2[-3:])
        res = json.load(open(out_path)) if os.path.exists(out_path) else {}  # re-read: runs may go in parallel
        res[name] = r
        print(f"[pos] {name}: silicone {r['silicone_test']['overall']:.4f} realistic zero-shot "
              f"{r['realistic_test_zero_shot']['overall']:.4f} fine-tuned {r['realistic_test']['overall']:.4f}", flush=True)
        C.save_json(out_path, res)


if __name__ == "__main__":
    main()
