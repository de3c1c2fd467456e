"""Env state -> PPI observation, PPI chunk -> env actions: a policy for envs_mjx.rollout.

The PPI policy (ppi_jax) sees a batch of observations ``points, features,
proprio, query_points, lang``; an envs_mjx rollout calls a policy on ONE env
state. This adapter builds that observation with the functions the training
batches use (``ppi_jax.observation``, the observation contract):

- ``points``/``features``: ``model.num_points`` points drawn from the env's cloud
  inside the training crop box ``data.crop_lo/hi`` (all points when none is set),
  features = the colours quantised to 8 bits like the stored demonstrations;
- ``query_points``: ``model.num_query`` points of the tracked object in the FIRST
  frame of the episode, chosen once in ``init`` and kept in the rollout carry;
- ``lang``: the one-hot instruction id, zero-padded to ``model.lang_dim``;
- ``proprio``: the hands' current poses.

The policy's chunk ``(2, H, 8)`` starts with the current pose (index 0), so
the env receives ``actions[1:]`` as ``(H - 1, 2, 8)``.

The rollout carry is a dict: ``query_points (Nq, 3)`` and the interfaces of the
latest call, ``keyposes (2, K, 8)`` and ``pointflow (K, Nq, 3)`` (the ones the
model's variant predicts; zeros before the first call), and ``inputs_finite ()``
bool, False when that call's observation held a NaN or inf (``policy.sample``
flags it inside the jitted rollout; its actions are then NaN). The rollout's
``carry_log`` thus records every prediction for the harness (``bridge.harness``) to
score against the simulator's ground truth, and every non-finite input for it
to count.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from envs_mjx.rollout import Policy as RolloutPolicy
from ppi_jax import observation as contract
from ppi_jax import presets


def quantise_colors(colors: jax.Array) -> jax.Array:
    """(..., 3) colours in [0, 1] -> (..., 3) features of their bytes (``color_features``)."""
    return contract.color_features(colors)


def query_points(points, segment, segment_id: int, num_query: int, key) -> jax.Array:
    """(N, 3), (N,) -> (num_query, 3) points of segment ``segment_id`` (``sample_queries``).

    ``observation.first_frame_queries`` gives those of the tracked object.
    """
    idx = contract.sample_queries(key, jnp.asarray(segment) == segment_id, num_query)
    return jnp.asarray(points)[idx]


def frame_observation(state) -> dict:
    """An env state's observation dict with its instruction id (``observation`` module)."""
    return {**state.obs, "instruction": state.info["instruction"]}


def observation(state, queries: jax.Array, cfg, key: jax.Array, crop=None) -> dict:
    """One env state -> a batch-of-one PPI observation (shapes of ``policy.expected_shapes``).

    ``crop``: optional ``(lo, hi)`` box the points are drawn from (``data.input_crop``).
    """
    inputs = contract.observe(
        key, frame_observation(state), queries, num_points=int(cfg.num_points),
        lang_dim=int(cfg.lang_dim), crop=crop,
    )  # fmt: skip
    return {name: value[None] for name, value in inputs.items()}


def chunk_to_env_actions(actions: jax.Array) -> jax.Array:
    """(1, 2, H, 8) policy chunk -> (H - 1, 2, 8) env actions (index 0 is the current pose)."""
    return jnp.swapaxes(actions[0], 0, 1)[1:]


def make_rollout_policy(
    policy,
    tracked_object: int,
    *,
    crop=None,
    sampler: str | None = None,
    steps: int | None = None,
) -> RolloutPolicy:
    """Wraps a ``ppi_jax`` policy as an ``envs_mjx.rollout.Policy(init, act)``.

    Args:
      policy: ``ppi_jax.policy.Policy`` (e.g. from ``load_policy``).
      tracked_object: the env's ``tracked_object``.
      crop: the training input crop ``(lo, hi)`` (``ppi_jax.data.input_crop``) or None.
      sampler, steps: override the model's sampler / number of denoising steps.
    """
    cfg = policy.config
    use_pf, use_kp, _ = presets.stages(cfg)
    k, nq = int(cfg.num_keyposes), int(cfg.num_query)
    interfaces = {"keyposes": ((2, k, 8), use_kp), "pointflow": ((k, nq, 3), use_pf)}

    def init(params, state, key):
        del params
        queries = contract.first_frame_queries(key, state.obs, tracked_object, nq)
        carry = {"query_points": queries}
        carry.update({name: jnp.zeros(shape) for name, (shape, used) in interfaces.items()
                      if used})  # fmt: skip
        carry["inputs_finite"] = jnp.asarray(True)
        return carry

    def act(params, state, carry, key):
        obs_key, sample_key = jax.random.split(key)
        obs = observation(state, carry["query_points"], cfg, obs_key, crop)
        out = policy.sample(params, obs, sample_key, sampler=sampler, steps=steps)
        updated = (*interfaces, "inputs_finite")
        carry = {name: (out[name][0] if name in updated else value)
                 for name, value in carry.items()}  # fmt: skip
        return chunk_to_env_actions(out["actions"]), carry

    return RolloutPolicy(init=init, act=act)


def interface_predictions(carry) -> dict | None:
    """Query points and predicted interfaces from a logged policy carry, None if absent.

    ``carry``: the ``carry_log["carry"]`` of a rollout, (E, P, ...) leaves; the PPI
    adapter's carry is a dict with ``query_points`` and the predicted ``keyposes`` /
    ``pointflow`` (this module); the expert's is its plan.
    """
    if not isinstance(carry, dict) or "query_points" not in carry:
        return None
    return {
        "query_points": np.asarray(carry["query_points"][:, 0]),  # fixed at reset
        "keyposes": None if "keyposes" not in carry else np.asarray(carry["keyposes"]),
        "pointflow": None if "pointflow" not in carry else np.asarray(carry["pointflow"]),
    }
