"""Training-time input augmentation (pure, keyed; the trainer applies it, never inference).

``perturb_proprio``: Gaussian noise on the hands' positions in the observation only, not in
the targets. A behaviour-cloning policy that sees the exact current pose can lower its loss by
extrapolating the hand's own motion instead of reading the scene; closed loop, where its own
small errors move the hand off the demonstrated states, that shortcut compounds ("copycat"
behaviour). Noisy proprio makes the scene the reliable cue. Quaternions and openness stay
exact.
"""

from __future__ import annotations

import jax


def perturb_proprio(batch: dict, key: jax.Array, std: float) -> dict:
    """``batch`` with N(0, std^2) added to ``proprio[..., :3]`` (world units).

    Args:
      batch: training batch with ``proprio`` (B, 2, 8) = [xyz, qxyzw, open] per hand.
      key: PRNG key.
      std: noise standard deviation in world units (metres); 0 returns ``batch`` itself.
    Returns:
      A new dict; every other entry is the same array.
    """
    if std < 0:
        raise ValueError(f"proprio noise std must be >= 0, got {std}")
    if std == 0:
        return batch
    proprio = batch["proprio"]
    noise = std * jax.random.normal(key, proprio.shape[:-1] + (3,), proprio.dtype)
    return {**batch, "proprio": proprio.at[..., :3].add(noise)}
