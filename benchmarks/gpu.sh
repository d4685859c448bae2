#!/usr/bin/env bash
# On a GPU host: every model's inference at the paper's size (T=32, 112x112, width 1.0) at
# batch 1 and 32 in fp32 and bf16, and one paper-profile training epoch of TDL simplified,
# written to results/gpu/. Run from the repository root: bash benchmarks/gpu.sh [DATASET]
# DATASET: a dataset folder for the training epoch (default: the paper-size synthetic data,
# which takes a while to generate the first time).
set -euo pipefail
cd "$(dirname "$0")/.."
out=results/gpu
mkdir -p "$out"
export MLFLOW_TRACKING_URI="${MLFLOW_TRACKING_URI:-sqlite:///$PWD/$out/mlflow.db}"
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv > "$out/device.csv"
python -c "import torch; print(torch.__version__, torch.version.cuda)" > "$out/torch.txt"

for precision in fp32 bf16; do
    amp=off
    [ "$precision" = bf16 ] && amp=bf16
    bench perf models --device cuda --window 32 --image-size 112 --width 1.0 \
        --batch-sizes 1,32 --repeats 30 --warmup 5 --set channels_last=true --set amp=$amp \
        --csv "$out/inference_${precision}.csv" | tee "$out/inference_${precision}.txt"
done

data_args=()
[ $# -ge 1 ] && data_args=(--data "$1")
# One epoch of the paper profile (batch 32, 112x112, full width), 8 loader workers.
bench run --model tdl_simplified --profile paper --device cuda --workers 8 \
    --set epochs=1 --set amp=bf16 --set channels_last=true --experiment visforce-gpu \
    "${data_args[@]}" 2>&1 | tee "$out/train_epoch.txt"
python - "$out" <<'PY'
import sys
from mlflow.tracking import MlflowClient
client = MlflowClient()
exp = client.get_experiment_by_name("visforce-gpu")
(run,) = client.search_runs([exp.experiment_id], order_by=["attributes.start_time DESC"], max_results=1)
m = run.data.metrics
with open(f"{sys.argv[1]}/train_epoch.md", "w") as f:
    f.write(f"# One paper-profile epoch of tdl_simplified on {run.data.tags['bench.device']}\n\n")
    for k in ("epoch_seconds", "train_samples_per_s", "test_r2", "infer_ms_per_sample_b32"):
        f.write(f"- {k}: {m.get(k)}\n")
    f.write(f"- run: {run.info.run_id}\n")
PY
echo "wrote $out/"
