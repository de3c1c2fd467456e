"""Simulator ground truth logged inside jitted rollouts, and per-episode contact counts.

An evaluation needs, besides success, the simulator's own record of what happened:
where the hands and the objects were at every step (to score a policy's predicted
keyposes and pointflow against them after the episode, ``ppi_jax.evaluation``) and
how often the hands hit the table. :func:`ground_truth_step` is the ``step_log``
function of ``envs_mjx.rollout.rollout_episodes`` that records exactly that, a
few hundred bytes per step instead of the point clouds of ``return_trajectory``.

Hand-table contact: every env reports ``metrics["table_contacts"]``, the number
of hand geoms (palm and fingers of either hand) whose signed contact distance to
the table-top plane is below ``base.TOUCH_DIST`` in a state (see
``base.contact_summary``). :func:`table_contact_counts` sums it over the steps
of an episode.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

__all__ = ["ground_truth_step", "table_contact_counts"]


def ground_truth_step(state, action: jax.Array, next_state) -> dict:
    """What an evaluation keeps of one env step (a ``step_log`` for the rollout).

    Args:
      state: the (unbatched) env state ``action`` was taken in.
      action: (2, 8) the executed action.
      next_state: the state it led to.

    Returns:
      dict with ``proprio (2, 8)`` measured hand poses and openness, ``joint_vel (J,)``
      and ``object_pose (n_obj, 7)`` [xyz, qxyzw] of ``state``, the ``action (2, 8)``,
      and ``table_contacts ()`` float32, the hand geoms touching the table in
      ``next_state``.
    """
    return {
        "proprio": state.obs["proprio"],
        "joint_vel": state.obs["joint_vel"],
        "object_pose": state.info["object_pose"],
        "action": jnp.asarray(action, jnp.float32),
        "table_contacts": jnp.asarray(next_state.metrics["table_contacts"], jnp.float32),
    }


def table_contact_counts(table_contacts: np.ndarray) -> dict[str, np.ndarray]:
    """Per-episode hand-table contact counts.

    Args:
      table_contacts: (E, T) hand geoms touching the table after each env step
        (``ground_truth_step``'s ``table_contacts``).

    Returns:
      ``table_contacts (E,)`` int64, the sum over the T steps (contact-steps: a hand
      geom resting on the table for 3 steps counts 3), and ``table_contact_steps
      (E,)`` int64, the steps with at least one hand geom on the table.
    """
    counts = np.rint(np.asarray(table_contacts, np.float64)).astype(np.int64)
    if counts.ndim != 2:
        raise ValueError(f"table_contacts must be (E, T), got shape {counts.shape}")
    return {
        "table_contacts": counts.sum(axis=1),
        "table_contact_steps": (counts > 0).sum(axis=1),
    }
