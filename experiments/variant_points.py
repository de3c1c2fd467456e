"""What the policy's input points see in each generalisation scene: a diagnostic table.

    python -m experiments.variant_points --task lift_ball --variants all --episodes 32 \\
        --json docs/variant_points_lift_ball.json

For each scene (``envs_mjx.variants``), ``--episodes`` reset states are observed the
way a trained ``cpu``-preset policy observes them (its crop box and point count from
``experiments/configs/ppi.py``, the rollout adapter's subsampling,
``experiments.bridge.adapter.observation``), and the table reports, averaged over the
episodes: the share of the policy's points on the tracked object, on the other
objects, on the arms and on the background (table, scenery and any distractors:
distractors are background in the segmentation), and the mean colour feature of the
tracked object's points and of all points. A scene that moves many points off the
object, or moves the colour features far from the default scene's, shows it here
before any policy is trained on it. ``--set KEY=VALUE`` changes the config first, as the
sweep's ``--set`` does (e.g. a narrower crop box: ``--set data.crop_lo=[0.12,-0.34,0.76]``).
"""

from __future__ import annotations

import argparse
import json
import sys

import numpy as np

from experiments.overrides import parse_override, training_config

SEGMENT_NAMES = ("background", "left arm", "right arm")


def task_config(task: str, overrides=()):
    """The task's ``cpu`` training config with ``overrides`` set (``overrides.training_config``)."""
    return training_config(task, "cpu", overrides)


def scene_points(task: str, variant: str, episodes: int, seed: int = 0, config=None) -> dict:
    """Segment shares and colour means of the policy's points at reset, one scene.

    Returns ``object``, ``other_objects``, ``arms``, ``background`` (fractions of the
    policy's points, mean over episodes), ``object_points`` (mean count),
    ``object_rgb`` and ``all_rgb`` (mean colour feature, 3 floats), ``num_points``.
    """
    import jax
    import jax.numpy as jnp

    from experiments import bridge
    from ppi_jax import observation
    from ppi_jax.data import input_crop

    config = config or task_config(task)
    env = bridge.make_env(task, variant, run_config=config)
    cfg, crop = config.model, input_crop(config.data)
    tracked = observation.object_segment_id(env.tracked_object)

    def observe(key):
        reset_key, obs_key = jax.random.split(key)
        state = env.reset(reset_key)
        queries = state.obs["points"][: cfg.num_query]
        obs = bridge.adapter.observation(state, queries, cfg, obs_key, crop=crop)
        # The adapter's own draw of points, repeated to read their segment ids.
        points = state.obs["points"]
        idx = observation.sample_points(
            obs_key, observation.crop_mask(points, crop), int(cfg.num_points)
        )
        same = jnp.all(points[idx] == obs["points"][0])
        return obs["features"][0], state.obs["segment"][idx], same

    keys = jax.random.split(jax.random.PRNGKey(seed), episodes)
    features, segments, same = jax.device_get(jax.jit(jax.vmap(observe))(keys))
    if not np.all(same):
        raise RuntimeError("the adapter's point draw changed: segment ids would not line up")
    features, segments = np.asarray(features), np.asarray(segments)
    on_object = segments == tracked
    on_objects = segments >= observation.OBJECT_SEGMENT_OFFSET
    arm_ids = (observation.SEGMENT_LEFT_ARM, observation.SEGMENT_RIGHT_ARM)
    shares = {
        "object": float(on_object.mean()),
        "other_objects": float((on_objects & ~on_object).mean()),
        "arms": float(np.isin(segments, arm_ids).mean()),
        "background": float((segments == observation.SEGMENT_BACKGROUND).mean()),
    }
    object_rgb = features[on_object].mean(axis=0) if on_object.any() else np.full(3, np.nan)
    return {
        **shares,
        "object_points": float(on_object.sum(axis=1).mean()),
        "object_rgb": [float(x) for x in object_rgb],
        "all_rgb": [float(x) for x in features.reshape(-1, features.shape[-1]).mean(axis=0)],
        "num_points": int(cfg.num_points),
    }


def format_table(task: str, rows: dict) -> str:
    lines = [f"Policy input points at reset, {task} (cpu preset: crop box and point count)", "",
             "| scene | object | other objects | arms | background | object points | "
             "object RGB | all RGB |", "|---|---|---|---|---|---|---|---|"]  # fmt: skip
    for name, r in rows.items():
        rgb = "/".join(f"{x:.2f}" for x in r["object_rgb"])
        all_rgb = "/".join(f"{x:.2f}" for x in r["all_rgb"])
        lines.append(
            f"| {name} | {100 * r['object']:.1f} % | {100 * r['other_objects']:.1f} % | "
            f"{100 * r['arms']:.1f} % | {100 * r['background']:.1f} % | "
            f"{r['object_points']:.1f} of {r['num_points']} | {rgb} | {all_rgb} |"
        )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    from envs_mjx import registry
    from envs_mjx import variants as scenes

    p = argparse.ArgumentParser(prog="python -m experiments.variant_points", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)  # fmt: skip
    p.add_argument("--task", default="lift_ball")
    p.add_argument("--variants", nargs="+", default=["all"])
    p.add_argument("--episodes", type=int, default=32)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", default="", help="also write the rows here")
    p.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        type=parse_override,
        help="config value (dotted key; repeatable)",
    )
    args = p.parse_args(argv)
    try:
        if args.task not in registry.ALL_TASKS:
            raise ValueError(f"unknown task {args.task!r}; valid: {', '.join(registry.ALL_TASKS)}")
        if args.episodes < 1:
            raise ValueError(f"--episodes must be >= 1, got {args.episodes}")
        names = scenes.expand(args.variants)
        config = task_config(args.task, args.overrides)
    except ValueError as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    names = (scenes.DEFAULT,) + tuple(n for n in names if n != scenes.DEFAULT)
    rows = {}
    for name in names:
        rows[name] = scene_points(args.task, name, args.episodes, args.seed, config)
        print(f"{name}: {100 * rows[name]['object']:.1f} % of the points on the object",
              flush=True)  # fmt: skip
    print(format_table(args.task, rows))
    if args.json:
        with open(args.json, "w") as f:
            record = {"task": args.task, "episodes": args.episodes, "seed": args.seed}
            if args.overrides:
                record["overrides"] = dict(args.overrides)
            json.dump({**record, "rows": rows}, f, indent=2)
    return 0


if __name__ == "__main__":
    sys.exit(main())
