#!/usr/bin/env bash
# Runs the whole vision training pipeline in order (CPU only). See models/README.md.
#   models/train_all.sh            # from the repository root
# Environment: HAPTICS_DATA (default /work/data) holds silicone/ and realistic/ exports;
#              caches and checkpoints go to $HAPTICS_DATA/cache and $HAPTICS_DATA/checkpoints.
set -euo pipefail
cd "$(dirname "$0")"
DATA="${HAPTICS_DATA:-/work/data}"
HAPTICS_BIN="${HAPTICS_BIN:-haptics}"
export PYTHONHASHSEED=0
mkdir -p "$DATA/logs" results onnx

# 0. datasets from the digital twin (a few minutes each)
[ -d "$DATA/silicone" ]  || "$HAPTICS_BIN" dataset export --suite silicone  --out "$DATA/silicone"
[ -d "$DATA/realistic" ] || "$HAPTICS_BIN" dataset export --suite realistic --out "$DATA/realistic"

# TORCH_THREADS=1 per process was 5-7x faster than 2 threads on the shared, loaded 2-core machine.
export TORCH_THREADS="${TORCH_THREADS:-1}"
CK="$DATA/checkpoints"
# 1. keypoint heatmap model: 14 min, then 11 more min from those weights at a lower lr (what produced the
#    committed model), each followed by a 3-min fine-tune on 90 realistic images
python3 train_keypoints.py --minutes 14 --ft-minutes 3                   2>&1 | tee "$DATA/logs/keypoints.log"
cp "$CK/keypoints.pt" "$CK/keypoints_run1.pt"
python3 train_keypoints.py --init "$CK/keypoints_run1.pt" --lr 1e-3 --minutes 11 --ft-minutes 3 \
                                                                          2>&1 | tee "$DATA/logs/keypoints2.log"
# 2. position estimators (FCN, GNN), silicone then fine-tuned on realistic (detector-like keypoint noise: 3 px shared
#    by both views + 1.2 px per view; invisible keypoints randomised)
python3 train_position.py --models fcn --minutes 4                        2>&1 | tee "$DATA/logs/position_fcn.log"
python3 train_position.py --models gnn --minutes 4                        2>&1 | tee "$DATA/logs/position_gnn.log"
# 3. contact classifiers: small CNN on crowd labels (default) and on contact_gt (comparison)
python3 train_contact.py --model small_cnn --labels crowd,gt --minutes 10 --ft-minutes 3 --lr 1e-3 \
                                                                          2>&1 | tee "$DATA/logs/contact_small_cnn.log"
# 4. EfficientNet-B3 (crowd labels only; 43 MB, written outside the repository). Lighter augmentation than the
#    paper's (jitter 20 px, no rotation / erasing): under the full set it stayed at the label prior for 400 steps.
python3 train_contact.py --model efficientnet_b3 --labels crowd --minutes 45 --ft-minutes 8 --bs 16 --lr 1e-3 \
    --jitter-px 20 --no-geometric \
    --onnx-out "$DATA/contact_efficientnet_b3.onnx"                       2>&1 | tee "$DATA/logs/contact_efficientnet_b3.log"
# 5. parity (PyTorch vs ONNX Runtime) + latency, end-to-end check, summary tables
python3 check_onnx.py --effnet "$DATA/contact_efficientnet_b3.onnx"       2>&1 | tee "$DATA/logs/check_onnx.log"
python3 eval_pipeline.py --frames 120 --effnet "$DATA/contact_efficientnet_b3.onnx" 2>&1 | tee "$DATA/logs/pipeline.log"
python3 summarize.py > results/tables.md
