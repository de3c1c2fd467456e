#!/usr/bin/env bash
# The most decisive GPU measurements for the open issue 2 (batch-1 latency) in ONE device
# call, for sessions where a machine comes rarely (steps of gpu.sh):
#   run(command="bash benchmarks/scripts/gpu_one.sh", carry=[".whl", ".baseline"], timeout_s=590)
# infer_ab once (this tree against .baseline/, see gpu.sh), the kernels-per-line profile,
# simple DDIM 5 with command buffers over the loop and off, then the FPS kernel settings. Step
# timeouts add up to 590 s plus the install; with little device time left run a subset,
# e.g. `AB_ROUNDS=1 bash benchmarks/scripts/gpu.sh infer_ab`. The issue-3/5 steps
# (env_default, env_fast, train) are `gpu_env.sh` and `gpu_pending.sh train`.
export AB_ROUNDS=1
exec bash "$(dirname "$0")/gpu.sh" infer_ab profile_infer infer fps
