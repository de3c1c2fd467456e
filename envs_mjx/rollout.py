"""Batched closed-loop rollouts of any policy as one jitted function.

The whole closed loop -- reset, a policy call every ``replan_every`` steps, the
env steps in between -- is traced once: ``vmap`` over episodes of a
``lax.scan`` over re-planning periods, each period an inner ``lax.scan`` over
the actions it executes open-loop (the PPI protocol: predict a chunk, execute
the first ``replan_every`` actions, predict again).

Policies come in two shapes (see the envs_mjx interface):

* a plain function ``act(params, state, key) -> actions (H, 2, 8)``;
* a :class:`Policy` ``(init, act)`` with memory: ``init(params, state, key) ->
  carry`` runs once on the reset state, ``act(params, state, carry, key) ->
  (actions (H, 2, 8), carry)`` at every re-plan.

Both see ONE unbatched env state; the rollout batches them with ``vmap``. The
rollout executes ``actions[:replan_every]``: a policy whose chunk starts with
the current pose (PPI's index 0) drops that entry itself.

Episodes keep stepping after success: ``success`` is a latch ("reached at any
step"), ``final_success`` is the value at the last step, so a policy that
lifts a ball and drops it again counts as a success with ``final_success``
False. Keeping every episode stepping keeps all shapes static and costs nothing
extra under ``vmap`` (a frozen episode would be computed and discarded anyway).

Logging for evaluation: ``step_log(state, action, next_state) -> pytree`` (any
pure function) is recorded at every env step, and ``carry_log=True`` records
the policy's carry after each policy call with the step it was made at; both
are outputs only (they never change the dynamics) and far smaller than the
full ``return_trajectory`` record with its point clouds. Interface-quality
metrics (``ppi_jax.evaluation``) are computed from them after the rollout.

Point clouds: rendering is most of a step's cost on CPU and the policy reads
the cloud only when it re-plans, so by default (``cloud="replan"``) the env
steps between policy calls skip it (``env.step_without_cloud``) and the cloud
is rendered just before each call (``env.with_cloud``), with the key the
every-step renderer would have used: the policy sees the same observations.
``cloud="every_step"`` renders at every step (as a return_trajectory rollout
always does, since it records every observation); ``cloud="none"`` never
re-renders after the reset, for policies that do not read the cloud (the
expert). Envs without ``step_without_cloud`` always render every step.

PRNG discipline: episode ``i`` of ``rollout(..., key, ...)`` uses
``fold_in(key, i)``, so its random draws do not depend on ``num_envs`` (its
floating-point results can: XLA rounds vmapped physics differently at another
batch width, and contacts grow the difference, so results reproduce for a given
seed and batch size); that key
is split into named keys for the reset, the policy's ``init`` and its ``act``,
and the act key is ``fold_in``-ed with the step at which the policy is called.
"""

from __future__ import annotations

import collections
from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

CLOUD_MODES = ("replan", "every_step", "none")

__all__ = [
    "CLOUD_MODES",
    "IdentityCache",
    "Policy",
    "as_policy",
    "episode_keys",
    "expert_policy",
    "rollout",
    "rollout_episodes",
]


class Policy(NamedTuple):
    """A policy with memory.

    Attributes:
      init: ``init(params, state, key) -> carry``, called once on the reset state.
      act: ``act(params, state, carry, key) -> (actions (H, 2, 8), carry)``,
        called every ``replan_every`` steps; ``actions[:replan_every]`` are executed.
    """

    init: Callable[[Any, Any, jax.Array], Any]
    act: Callable[[Any, Any, Any, jax.Array], tuple[jax.Array, Any]]


def _empty_carry(params, state, key):
    """Carry of a memoryless policy: an empty pytree."""
    del params, state, key
    return ()


def as_policy(policy: Policy | Callable) -> Policy:
    """Returns ``policy`` as a :class:`Policy` (a plain ``act`` gets an empty carry)."""
    if isinstance(policy, Policy):
        return policy
    if not callable(policy):
        raise ValueError(
            "policy must be a callable act(params, state, key) -> actions or a "
            f"Policy(init, act); got {type(policy).__name__}"
        )

    def act(params, state, carry, key):
        return policy(params, state, key), carry

    return Policy(init=_empty_carry, act=act)


class IdentityCache:
    """A small LRU cache keyed by object identity (and a tuple of hashable settings).

    Envs hold device arrays (an ``mjx.Model``) and are not hashable; keying by
    ``id`` and keeping a strong reference to the keyed objects makes the id
    unambiguous for as long as the entry lives.
    """

    def __init__(self, max_entries: int):
        self._entries: collections.OrderedDict = collections.OrderedDict()
        self._max_entries = max_entries

    def get_or_build(self, objects: tuple, static: tuple, build: Callable[[], Any]):
        key = (tuple(id(o) for o in objects), static)
        if key in self._entries:
            self._entries.move_to_end(key)
            return self._entries[key][1]
        value = build()
        self._entries[key] = (objects, value)
        if len(self._entries) > self._max_entries:
            self._entries.popitem(last=False)
        return value

    def clear(self) -> None:
        self._entries.clear()


_EXPERT_CACHE = IdentityCache(max_entries=16)
_ROLLOUT_CACHE = IdentityCache(max_entries=32)


def expert_policy(env) -> Policy:
    """The scripted expert of ``env`` as a :class:`Policy`.

    Its carry is ``env.expert_plan(reset_state)``, a ``(T_plan, 2, 8)`` open-loop
    plan; ``act`` returns the plan from ``state.info["step"]`` on, as a chunk of
    ``T_plan`` actions (indices past the end repeat the last action), so any
    ``replan_every <= T_plan`` executes the plan unchanged. The same object is
    returned for the same env, so rollouts of the expert hit the compile cache.
    """

    def build() -> Policy:
        def init(params, state, key):
            del params, key
            return env.expert_plan(state)

        def act(params, state, plan, key):
            del params, key
            horizon = plan.shape[0]
            index = jnp.clip(state.info["step"] + jnp.arange(horizon), 0, horizon - 1)
            return plan[index], plan

        return Policy(init=init, act=act)

    return _EXPERT_CACHE.get_or_build((env,), (), build)


def episode_keys(key: jax.Array, num_episodes: int, first: int = 0) -> jax.Array:
    """Per-episode keys ``fold_in(key, first + i)`` for ``i < num_episodes``.

    Args:
      key: one PRNG key (raw ``(2,)`` uint32 or typed).
      num_episodes: how many keys.
      first: index of the first episode (demo generation resumes mid-way).

    Returns:
      keys: (num_episodes, ...) stacked keys of the same kind as ``key``.
    """
    indices = first + jnp.arange(num_episodes, dtype=jnp.uint32)
    return jax.vmap(jax.random.fold_in, in_axes=(None, 0))(key, indices)


def _check_positive_int(name: str, value) -> None:
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        raise ValueError(f"{name} must be a positive int; got {value!r}")


def _check_actions(actions: jax.Array, num_executed: int, action_shape: tuple) -> None:
    """Trace-time shape check of a policy's chunk: (H, *action_shape), H >= executed."""
    shape = tuple(actions.shape)
    if len(shape) != 1 + len(action_shape) or shape[1:] != tuple(action_shape):
        raise ValueError(
            f"policy actions must have shape (H, {', '.join(map(str, action_shape))}); got {shape}"
        )
    if shape[0] < num_executed:
        raise ValueError(
            f"policy returned a chunk of H={shape[0]} actions but {num_executed} are "
            f"executed per re-plan (replan_every); need H >= {num_executed}"
        )


class _Tally(NamedTuple):
    """Per-episode running statistics carried through the scan."""

    success: jax.Array  # () bool, latched
    steps_to_success: jax.Array  # () int32, -1 until success
    metric_sum: dict  # name -> () float32
    metric_max: dict  # name -> () float32


def _success_of(state) -> jax.Array:
    return state.metrics["success"] > 0.5


def _start_tally(state) -> _Tally:
    """Tally at reset; an env that is successful at reset counts as 0 steps."""
    success = _success_of(state)
    metrics = {k: jnp.asarray(v, jnp.float32) for k, v in state.metrics.items()}
    return _Tally(
        success=success,
        steps_to_success=jnp.where(success, 0, -1).astype(jnp.int32),
        metric_sum=jax.tree.map(jnp.zeros_like, metrics),
        metric_max=jax.tree.map(lambda m: jnp.full_like(m, -jnp.inf), metrics),
    )


def _update_tally(tally: _Tally, state, steps_taken: jax.Array) -> _Tally:
    """Folds in the state reached after ``steps_taken`` env steps."""
    success = _success_of(state)
    first_time = success & ~tally.success
    metrics = {k: jnp.asarray(v, jnp.float32) for k, v in state.metrics.items()}
    return _Tally(
        success=tally.success | success,
        steps_to_success=jnp.where(first_time, steps_taken, tally.steps_to_success),
        metric_sum=jax.tree.map(jnp.add, tally.metric_sum, metrics),
        metric_max=jax.tree.map(jnp.maximum, tally.metric_max, metrics),
    )


def _recorded_info(info: dict) -> dict:
    """Info entries worth stacking per step: all but the per-step PRNG keys."""
    return {k: v for k, v in info.items() if k not in ("key", "obs_key")}


def _select(live: jax.Array, new, old):
    """``new`` where ``live`` (a scalar bool) else ``old``, leaf by leaf."""
    return jax.tree.map(lambda a, b: jnp.where(live, a, b), new, old)


def _build_episode_fn(
    env,
    policy: Policy,
    max_steps: int,
    replan_every: int,
    return_trajectory: bool,
    step_log: Callable | None = None,
    carry_log: bool = False,
    cloud: str = "replan",
) -> Callable:
    """Returns ``episode(params, episode_key) -> dict`` for ONE episode (unbatched).

    ``env.step`` and ``policy.act`` each appear once in the traced graph (compile
    time of an MJX step on CPU is minutes): when ``max_steps`` is not a multiple
    of ``replan_every``, the last period runs whole and its steps past
    ``max_steps`` are discarded (state frozen, tally and trajectory untouched),
    wasting at most ``replan_every - 1`` env steps of compute.
    """
    action_shape = tuple(env.action_shape)
    num_executed = min(replan_every, max_steps)
    num_periods = -(-max_steps // num_executed)
    has_overrun = num_periods * num_executed != max_steps
    lazy = (
        cloud != "every_step"
        and not return_trajectory
        and getattr(env, "step_without_cloud", None) is not None
    )
    step_fn = env.step_without_cloud if lazy else env.step
    render_before_call = lazy and cloud == "replan"

    def env_step(inner, action):
        state, tally, t = inner
        next_state = step_fn(state, action)
        next_tally = _update_tally(tally, next_state, t + 1)
        if has_overrun:
            live = t < max_steps
            next_state = _select(live, next_state, state)
            next_tally = _select(live, next_tally, tally)
        record = {}
        if return_trajectory:
            # obs/info describe the state the action was taken in; reward,
            # done and metrics are the outcome of the action (RL transition).
            record["trajectory"] = {
                "obs": state.obs,
                "info": _recorded_info(state.info),
                "action": action,
                "reward": next_state.reward,
                "done": next_state.done,
                "metrics": next_state.metrics,
            }
        if step_log is not None:
            record["step_log"] = step_log(state, action, next_state)
        return (next_state, next_tally, t + 1), record

    def period(params, act_key, loop):
        """One policy call, then its first ``num_executed`` actions open-loop."""
        state, policy_carry, tally, t = loop
        if render_before_call:
            state = env.with_cloud(state)
        actions, policy_carry = policy.act(
            params, state, policy_carry, jax.random.fold_in(act_key, t)
        )
        _check_actions(actions, num_executed, action_shape)
        actions = actions[:num_executed].astype(jnp.float32)
        (state, tally, t_next), records = jax.lax.scan(env_step, (state, tally, t), actions)
        if carry_log:
            records["carry_log"] = {"step": t, "carry": policy_carry}
        return (state, policy_carry, tally, t_next), records

    def episode(params, episode_key):
        reset_key, init_key, act_key = jax.random.split(episode_key, 3)
        del episode_key
        state = env.reset(reset_key)
        policy_carry = policy.init(params, state, init_key)
        loop = (state, policy_carry, _start_tally(state), jnp.int32(0))
        loop, records = jax.lax.scan(
            lambda loop, _: period(params, act_key, loop), loop, length=num_periods
        )
        state, policy_carry, tally, _ = loop
        out = {
            "success": tally.success,
            "steps_to_success": tally.steps_to_success,
            "final_success": _success_of(state),
            "metrics": {
                **{f"{k}_mean": v / max_steps for k, v in tally.metric_sum.items()},
                **{f"{k}_max": v for k, v in tally.metric_max.items()},
            },
            "policy_carry": policy_carry,
        }
        for name in ("trajectory", "step_log"):
            if name in records:
                # (periods, num_executed, ...) -> (max_steps, ...)
                out[name] = jax.tree.map(
                    lambda x: x.reshape((-1,) + x.shape[2:])[:max_steps], records[name]
                )
        if carry_log:
            out["carry_log"] = records["carry_log"]  # (periods, ...)
        return out

    return episode


def _compiled_rollout(
    env,
    policy,
    max_steps: int,
    replan_every: int,
    return_trajectory: bool,
    step_log: Callable | None = None,
    carry_log: bool = False,
    cloud: str = "replan",
) -> Callable:
    """The jitted batched rollout, cached per (env, policy, static settings).

    ``jax.jit`` then caches compilations per argument shapes (number of
    episodes, params structure), so repeated calls do not re-trace. A
    ``step_log`` function is part of the key by identity: pass the same
    function object to share the compilation.
    """

    def build():
        episode = _build_episode_fn(
            env, as_policy(policy), max_steps, replan_every, return_trajectory, step_log,
            carry_log, cloud,
        )  # fmt: skip
        return jax.jit(jax.vmap(episode, in_axes=(None, 0)))

    # A Policy is keyed by its two functions, so equal Policies share the cache.
    identity = (env, *policy) if isinstance(policy, Policy) else (env, policy)
    static = (max_steps, replan_every, return_trajectory, step_log, bool(carry_log), cloud)
    return _ROLLOUT_CACHE.get_or_build(identity, static, build)


def rollout_episodes(
    env,
    policy: Policy | Callable,
    params: Any,
    keys: jax.Array,
    max_steps: int,
    replan_every: int,
    *,
    return_trajectory: bool = False,
    step_log: Callable | None = None,
    carry_log: bool = False,
    cloud: str = "replan",
) -> dict:
    """Rolls out one episode per key, batched, as one jitted function.

    Args:
      env: an envs_mjx env (``reset``, ``step``, ``action_shape``).
      policy: ``act(params, state, key)`` or ``Policy(init, act)``.
      params: the policy's parameters (any pytree; shared by all episodes).
      keys: (E, ...) one PRNG key per episode (see :func:`episode_keys`).
      max_steps: env steps per episode.
      replan_every: env steps between policy calls (the chunk prefix executed).
      return_trajectory: also return the per-step trajectory.
      step_log: optional ``step_log(state, action, next_state) -> pytree``, a pure
        function recorded at every env step (``state`` is the one ``action`` was
        taken in, ``next_state`` its outcome), e.g. ``envs_mjx.metrics.ground_truth_step``.
      carry_log: also record the policy's carry after every policy call.
      cloud: when the point cloud is rendered: ``"replan"`` (before each policy
        call), ``"every_step"`` or ``"none"`` (only at reset); see the module
        docstring. Per-episode results of ``"replan"`` and ``"every_step"`` are
        the same.

    Returns:
      A dict of per-episode arrays, leading axis E:
        ``success`` (E,) bool: success reached at any step (a latch);
        ``steps_to_success`` (E,) int32: env steps until the first success, -1 if
          never (0 if already successful at reset);
        ``final_success`` (E,) bool: success at the last step;
        ``metrics``: ``<name>_mean`` and ``<name>_max`` (E,) float32 of every env
          metric over the ``max_steps`` steps;
        ``policy_carry``: the policy's final carry, batched;
        ``trajectory`` (if asked): ``obs`` and ``info`` (minus ``key``) of the
          state each action was taken in, ``action`` (E, T, 2, 8), and the
          ``reward``, ``done``, ``metrics`` that action led to; T = max_steps;
        ``step_log`` (if asked): the pytree of ``step_log`` with axes (E, T, ...);
        ``carry_log`` (if asked): ``step`` (E, P) int32, the env step of each of the
          P = ceil(max_steps / replan_every) policy calls, and ``carry`` (E, P, ...),
          the carry that call returned.
    """
    _check_positive_int("max_steps", max_steps)
    _check_positive_int("replan_every", replan_every)
    typed = jax.dtypes.issubdtype(keys.dtype, jax.dtypes.prng_key)
    if keys.ndim != (1 if typed else 2) or keys.shape[0] < 1:
        raise ValueError(
            "keys must be a batch of PRNG keys, (E,) typed or (E, 2) raw uint32; "
            f"got shape {tuple(keys.shape)} dtype {keys.dtype}"
        )
    if step_log is not None and not callable(step_log):
        raise ValueError(f"step_log must be a function or None; got {type(step_log).__name__}")
    if cloud not in CLOUD_MODES:
        raise ValueError(f"cloud must be one of {CLOUD_MODES}; got {cloud!r}")
    run = _compiled_rollout(
        env, policy, max_steps, replan_every, return_trajectory, step_log, carry_log, cloud
    )
    return run(params, keys)


def rollout(
    env,
    policy: Policy | Callable,
    params: Any,
    key: jax.Array,
    num_envs: int,
    max_steps: int,
    replan_every: int,
    *,
    return_trajectory: bool = False,
    step_log: Callable | None = None,
    carry_log: bool = False,
    cloud: str = "replan",
) -> dict:
    """Rolls out ``num_envs`` episodes; episode ``i`` uses ``fold_in(key, i)``.

    See :func:`rollout_episodes` for the arguments and the returned dict.
    """
    _check_positive_int("num_envs", num_envs)
    return rollout_episodes(
        env,
        policy,
        params,
        episode_keys(key, num_envs),
        max_steps,
        replan_every,
        return_trajectory=return_trajectory,
        step_log=step_log,
        carry_log=carry_log,
        cloud=cloud,
    )
