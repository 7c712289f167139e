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

# 1. keypoint heatmap model (+ fine-tune on 90 realistic images)
python3 train_keypoints.py --minutes 14 --ft-minutes 3           2>&1 | tee "$DATA/logs/keypoints.log"
# 2. position estimators (FCN, GNN), silicone then fine-tuned on realistic
python3 train_position.py --models fcn,gnn --minutes 4          2>&1 | tee "$DATA/logs/position.log"
# 3. contact classifiers: small CNN on crowd labels (default) and on contact_gt (comparison)
python3 train_contact.py --model small_cnn --labels crowd,gt --minutes 4 2>&1 | tee "$DATA/logs/contact_small_cnn.log"
# 4. EfficientNet-B3 (crowd labels only; 47 MB, written outside the repo unless you say otherwise)
python3 train_contact.py --model efficientnet_b3 --labels crowd --epochs 150 --minutes 10 --bs 16 \
    --onnx-out "$DATA/contact_efficientnet_b3.onnx"            2>&1 | tee "$DATA/logs/contact_efficientnet_b3.log"
# 5. parity (PyTorch vs ONNX Runtime) + latency, then the summary tables
python3 check_onnx.py --effnet "$DATA/contact_efficientnet_b3.onnx" 2>&1 | tee "$DATA/logs/check_onnx.log"
python3 summarize.py                                            2>&1 | tee results/tables.md
