"""One still PNG per registered task at reset, for the README.

    python -m experiments.render_stills --out docs/images
    python -m experiments.render_stills --tasks lift_ball push_box --camera overhead \\
        --width 480 --height 360

Each task's env is reset with ``PRNGKey(--seed)`` and its state ray-cast from one of
its cameras (``envs_mjx.video``) into ``OUT/<task>.png``. The env is loaded with a
tiny point cloud and tiny observation cameras: they only shape the observation, not
the scene, and keep the jitted reset quick to compile (about 10 s a task on a CPU).
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import jax
import numpy as np

from envs_mjx import registry, video

# Observation settings that make reset cheap; the scene does not depend on them.
_CHEAP_OBSERVATION = {"num_points": 64, "camera_width": 8, "camera_height": 8}


def render_still(env, spec, key) -> np.ndarray:
    """(H, W, 3) uint8 image of ``env`` reset with ``key``, seen by camera ``spec``."""
    state = jax.jit(env.reset)(key)
    poses = video.geom_poses(state.data)
    render = video.make_renderer(env.mjx_model, spec)
    return render(poses["geom_xpos"][None], poses["geom_xmat"][None])[0]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", default="docs/images", help="directory of the PNGs")
    parser.add_argument("--tasks", nargs="+", default=list(registry.ALL_TASKS))
    parser.add_argument("--camera", default="front", help="the env camera to render from")
    parser.add_argument("--width", type=int, default=320)
    parser.add_argument("--height", type=int, default=240)
    parser.add_argument("--seed", type=int, default=0, help="reset key PRNGKey(seed)")
    return parser


def main(argv: list[str] | None = None, log=print) -> int:
    args = build_parser().parse_args(argv)
    if args.width < 1 or args.height < 1:
        print("error: --width and --height must be >= 1", file=sys.stderr)
        return 2
    try:
        envs = [(task, registry.load(task, **_CHEAP_OBSERVATION)) for task in args.tasks]
        specs = [video.video_camera(env.cameras, args.camera, args.width, args.height)
                 for _, env in envs]  # fmt: skip
    except ValueError as error:  # unknown task or camera: no traceback
        print(f"error: {error}", file=sys.stderr)
        return 2
    for (task, env), spec in zip(envs, specs, strict=True):
        start = time.perf_counter()
        image = render_still(env, spec, jax.random.PRNGKey(args.seed))
        path = video.write_image(os.path.join(args.out, f"{task}.png"), image)
        log(f"{task}: {path} ({os.path.getsize(path) / 1024:.0f} KB, "
            f"{time.perf_counter() - start:.0f} s)")  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main())
