#!/usr/bin/env bash
# The most decisive GPU measurements of issues 3, 5 and 2 in ONE device call, for sessions
# where a machine comes rarely (steps of gpu.sh; with little device time left, run a subset,
# e.g. `bash benchmarks/scripts/gpu.sh infer env_default`):
#   run(command="bash benchmarks/scripts/gpu_one.sh", carry=[".whl"], timeout_s=590)
# Step timeouts add up to 580 s plus the install; only a call whose steps all run to their
# limits loses the end of the last one.
exec bash "$(dirname "$0")/gpu.sh" env_default env_fast train infer
