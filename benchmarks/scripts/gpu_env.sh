#!/usr/bin/env bash
# Issue 3 on the device, one call of < 10 min (steps of gpu.sh):
#   run(command="bash benchmarks/scripts/gpu_env.sh", carry=[".whl"], timeout_s=590)
exec bash "$(dirname "$0")/gpu.sh" env_default env_nocap env_obs_mjxray env_ls4 env_fast expert
