"""Print Table 1 (contact) and Table 2 (position) from models/results/*.json next to the paper's numbers."""
import json
import os

R = os.path.join(os.path.dirname(os.path.abspath(__file__)), "results")

PAPER_CONTACT = {  # (accuracy, precision, recall, F1) silicone / realistic
    ("small_cnn", "gt"): ((0.964, 0.982, 0.975, 0.979), (0.820, 0.863, 0.853, 0.855)),
    ("small_cnn", "crowd"): ((0.916, 0.992, 0.908, 0.948), (0.848, 0.861, 0.909, 0.882)),
    ("efficientnet_b3", "gt"): ((0.975, 0.983, 0.988, 0.985), (0.875, 0.844, 0.988, 0.909)),
    ("efficientnet_b3", "crowd"): ((0.959, 0.990, 0.960, 0.975), (0.899, 0.873, 0.986, 0.925)),
}
PAPER_POS = {("gnn", "silicone"): (0.087, 0.052, 0.121, 0.089), ("fcn", "silicone"): (0.085, 0.047, 0.122, 0.085),
             ("gnn", "realistic"): (0.091, 0.041, 0.141, 0.093), ("fcn", "realistic"): (0.088, 0.043, 0.133, 0.087)}


def load(name):
    p = os.path.join(R, name)
    return json.load(open(p)) if os.path.exists(p) else None


def fmt(m):
    return " | ".join(f"{m[k]:.3f}" for k in ("accuracy", "precision", "recall", "f1"))


def main():
    print("## Table 1 - contact detection against contact_gt (|F| > 0.2 N), threshold p >= 0.5, pooled over test frames")
    print("(realistic = after fine-tuning on the realistic training split; 'ours' per-demo F1 mean in brackets)\n")
    print("| model | label | silicone acc / prec / rec / F1 (ours) | paper silicone | realistic acc / prec / rec / F1 (ours) | paper realistic |")
    print("|---|---|---|---|---|---|")
    for model in ("small_cnn", "efficientnet_b3"):
        r = load(f"contact_{model}.json") or {}
        for label in ("gt", "crowd"):
            ps, pr = PAPER_CONTACT[(model, label)]
            pap_s = " / ".join(f"{v:.3f}" for v in ps); pap_r = " / ".join(f"{v:.3f}" for v in pr)
            if label not in r:
                print(f"| {model} | {label} | not run | {pap_s} | not run | {pap_r} |"); continue
            x = r[label]
            pdm = x["silicone_test"].get("per_demo_mean")
            s = fmt(x["silicone_test"]["pooled"]).replace(" | ", " / ") + (f" ({pdm['f1']:.3f})" if pdm else "")
            if "realistic_test" in x:
                q = fmt(x["realistic_test"]["pooled"]).replace(" | ", " / ") + f" ({x['realistic_test']['per_demo_mean']['f1']:.3f})"
            else:
                q = "not fine-tuned"
            print(f"| {model} | {label} | {s} | {pap_s} | {q} | {pap_r} |")
    print("\nZero-shot (silicone model on realistic test, before fine-tuning), F1:")
    for model in ("small_cnn", "efficientnet_b3"):
        r = load(f"contact_{model}.json") or {}
        for label, x in r.items():
            print(f"- {model} {label}: F1 {x['realistic_test_zero_shot']['pooled']['f1']:.3f}, "
                  f"train {x['train_s']:.0f} s / {x['epochs']} epochs, fine-tune {x.get('ft_s', 0):.0f} s / {x.get('ft_epochs', 0)} epochs")
    print("\n## Table 2 - normalised position RMSE on the test split (ground-truth keypoints as input)")
    print("per-demo RMSE per axis, mean over demos; overall = mean of the three axes (as the paper's table)\n")
    print("| suite | model | overall | X | Y | Z | paper overall / X / Y / Z |")
    print("|---|---|---|---|---|---|---|")
    r = load("position.json") or {}
    for suite, key in (("silicone", "silicone_test"), ("realistic (fine-tuned)", "realistic_test"), ("realistic (zero-shot)", "realistic_test_zero_shot")):
        for model in ("gnn", "fcn"):
            p = PAPER_POS.get((model, suite.split()[0]))
            pp = " / ".join(f"{v:.3f}" for v in p) if p and "zero" not in suite else "-"
            if model not in r:
                print(f"| {suite} | {model} | not run | | | | {pp} |"); continue
            t = r[model][key]
            print(f"| {suite} | {model} | {t['overall']:.3f} ± {t['overall_std']:.3f} | {t['x']:.3f} | {t['y']:.3f} | {t['z']:.3f} | {pp} |")
    for model in ("gnn", "fcn"):
        for key, what in (("silicone_test_seen_viewpoints", "training viewpoints"), ("silicone_test_unseen_viewpoints", "unseen viewpoints")):
            if model in r and key in r[model]:
                t = r[model][key]
                print(f"| silicone, {what} only ({t['n_demos']} demos) | {model} | {t['overall']:.3f} ± {t['overall_std']:.3f} | {t['x']:.3f} | {t['y']:.3f} | {t['z']:.3f} | - |")
    kp = load("keypoints.json")
    if kp:
        print("\n## Keypoint detector (full-res pixel error on visible keypoints)\n")
        for k in ("silicone_val", "realistic_test_before_ft", "realistic_test_after_ft"):
            if k in kp:
                v = kp[k]
                print(f"- {k}: median {v['median_px']:.1f} px, mean {v['mean_px']:.1f} px, PCK@10px {v['pck10']:.3f}, PCK@20px {v['pck20']:.3f}")
    pipe = load("pipeline.json")
    if pipe:
        print("\n## End-to-end (detected keypoints -> crop / position), sampled test frames\n")
        print("```\n" + json.dumps(pipe, indent=1) + "\n```")
    lat = load("latency.json")
    if lat:
        print("\n## ONNX Runtime 1.31.1 latency (CPU, shared 2-core machine), median / p99 ms\n")
        print("| model | input | 1 thread | 2 threads |\n|---|---|---|---|")
        for k, v in lat.items():
            print(f"| {k} | {v['input_shape']} | {v['threads_1']['median_ms']:.3f} / {v['threads_1']['p99_ms']:.3f} | "
                  f"{v['threads_2']['median_ms']:.3f} / {v['threads_2']['p99_ms']:.3f} |")


if __name__ == "__main__":
    main()
