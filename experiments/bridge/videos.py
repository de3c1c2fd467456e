"""Episode videos of closed-loop rollouts: what a rollout logs for them, and their rendering.

An evaluation that writes videos rolls out with :func:`recording_step_log` (the ground
truth of ``envs_mjx.metrics`` plus every state's geom poses); :func:`episode_recordings`
keeps what a video of an episode needs, and :func:`write_videos` ray-casts the frames
(``envs_mjx.video``) with the policy's predicted pointflow and keyposes drawn on the
frames they acted on. Logging is output only: the scores do not change.
"""

from __future__ import annotations

import numpy as np

from envs_mjx import metrics as env_metrics
from envs_mjx import video
from experiments.bridge.adapter import interface_predictions

DEFAULT_VIDEO_SIZE = (video.DEFAULT_WIDTH, video.DEFAULT_HEIGHT)


def recording_step_log(state, action, next_state) -> dict:
    """``ground_truth_step`` plus, under ``"video"``, the geom poses a frame is rendered from
    (``envs_mjx.video.recording_step``): the step log of evaluations that write videos."""
    return {
        **env_metrics.ground_truth_step(state, action, next_state),
        "video": video.recording_step(state, action, next_state),
    }


def episode_recordings(result: dict, count: int) -> list[dict]:
    """What a video needs of the first ``count`` episodes of a rollout batch (host arrays).

    ``result``: ``rollout_episodes(..., step_log=recording_step_log, carry_log=True)``.
    Each recording has ``geom_xpos (T, G, 3)``, ``geom_xmat (T, G, 3, 3)``, the env steps
    of the policy calls ``call_steps (P,)`` and their predictions ``pointflow (P, K, Nq, 3)``
    and ``keyposes (P, 2, K, 8)`` (None when the policy predicts none, as the expert).
    """
    poses, calls = result["step_log"]["video"], result["carry_log"]
    preds = interface_predictions(calls["carry"]) or {}
    recordings = []
    for i in range(count):
        recordings.append({
            "geom_xpos": np.asarray(poses["geom_xpos"][i]),
            "geom_xmat": np.asarray(poses["geom_xmat"][i]),
            "call_steps": np.asarray(calls["step"][i]),
            **{name: None if preds.get(name) is None else preds[name][i]
               for name in ("pointflow", "keyposes")},
        })  # fmt: skip
    return recordings


def write_videos(
    env,
    recordings: list[dict],
    paths: list[str],
    *,
    camera_name: str = "front",
    size: tuple[int, int] = DEFAULT_VIDEO_SIZE,
    log=print,
) -> list[str]:
    """Renders recordings (:func:`episode_recordings`) with their overlays to ``paths``.

    ``size``: (width, height) of the frames; one frame per env step, played in real time
    (``1 / env.control_dt`` frames per second).
    """
    spec = video.video_camera(env.cameras, camera_name, *size)
    render = video.make_renderer(env.mjx_model, spec)
    for i, (recording, path) in enumerate(zip(recordings, paths, strict=True)):
        frames = render(recording["geom_xpos"], recording["geom_xmat"])
        frames = video.overlay_episode(
            frames, spec, recording["call_steps"], pointflow=recording["pointflow"],
            keyposes=recording["keyposes"],
        )  # fmt: skip
        video.write_video(path, frames, fps=1.0 / env.control_dt)
        log(f"  video {i + 1}/{len(paths)}: {len(frames)} frames -> {path}")
    return paths
