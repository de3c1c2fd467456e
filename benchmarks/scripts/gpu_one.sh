#!/usr/bin/env bash
# The batch-1 latency measurements (the targets: paper DDIM 20 <= 30 ms, simple DDIM 5
# <= 3 ms on one H100) in ONE device call of < 10 min (steps of gpu.sh):
#   run(command="bash benchmarks/scripts/gpu_one.sh", carry=[".whl", ".baseline"], timeout_s=590)
# infer_ab once (this tree against .baseline/, see gpu.sh), the kernels-per-line profile,
# simple DDIM 5 with command buffers over the loop and off, then the FPS kernel settings. Step
# timeouts add up to 590 s plus the install; with little device time left run a subset,
# e.g. `AB_ROUNDS=1 bash benchmarks/scripts/gpu.sh infer_ab`. The env and training
# steps (env_default, env_fast, train) are `gpu_env.sh` and `gpu_pending.sh train`.
export AB_ROUNDS=1
exec bash "$(dirname "$0")/gpu.sh" infer_ab profile_infer infer fps
