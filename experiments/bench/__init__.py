"""Benchmarks and profilers, one module per tool: ``python -m experiments.bench.NAME``.

    attention     the attention products of one training step, each alone
    count_flops   GFLOP per sample of a preset's loss and gradient (XLA cost analysis)
    env           envs_mjx scene throughput: MJX physics, control steps, C MuJoCo
    eval          closed-loop evaluation throughput (episodes per minute)
    fps           farthest point sampling: the XLA loop per unroll and the Pallas kernel
    inference     latency of one jitted ``sample`` call
    pointnet_ops  FPS, ball query and grouping of the PointNet++ levels, each alone
    profile_step  a profiler trace of a loss gradient, ``sample`` or env step, by source line
    train         training throughput (samples/s), with and without the input pipeline

Each tool imports `common` (timer, machine description, JSON and Markdown output, model
overrides) and libraries, never another tool.
"""
