#!/usr/bin/env bash
# The training step with either gather gradient (train), then the batch-1 latency and env
# profiles (infer), in two device calls of < 10 min each (steps of gpu.sh):
#   run(command="bash benchmarks/scripts/gpu_pending.sh train", carry=[".whl"], timeout_s=590)
#   run(command="bash benchmarks/scripts/gpu_pending.sh infer", carry=[".whl"], timeout_s=590)
case ${1:-train} in
  train) exec bash "$(dirname "$0")/gpu.sh" pointnet_ops train train_native ;;
  infer) exec bash "$(dirname "$0")/gpu.sh" infer_all profile_env ;;
  *) echo "gpu_pending.sh: train or infer, got '$1'" >&2; exit 2 ;;
esac
