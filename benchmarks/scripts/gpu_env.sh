#!/usr/bin/env bash
# Env throughput on the GPU (lift_tray at batch 4096), one call of < 10 min (steps of gpu.sh):
#   run(command="bash benchmarks/scripts/gpu_env.sh", carry=[".whl"], timeout_s=590)
exec bash "$(dirname "$0")/gpu.sh" env_default env_nocap env_obs_mjxray env_ls4 env_fast expert
