"""Two equivalences of the model that each compile a gradient or several stacks (split from
test_model.py so that the two test workers of ``--dist loadfile`` share the load)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from test_model import _loss_and_grads


@pytest.mark.slow  # CI time: an equivalence of two forms, 50-100 s of compiling
def test_gather_gradient_modes_give_the_same_float32_gradients():
    # sa_gather_grad only changes how the scatter-add accumulates; in float32 both agree.
    results = {mode: _loss_and_grads(sa_gather_grad=mode)[1] for mode in ("float32", "native")}
    sa = results["float32"]["params"]["pointnet2"]
    assert float(jnp.max(jnp.abs(sa["sa_0"]["grouped_mlp"]["dense_0"]["kernel"]))) > 0
    for a, b in zip(
        jax.tree.leaves(results["float32"]), jax.tree.leaves(results["native"]), strict=True
    ):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-5, atol=1e-6)


@pytest.mark.slow  # CI time: an equivalence of two forms, 50-100 s of compiling
def test_pose_heads_equal_two_separate_heads():
    # PoseHeads runs the position and rotation heads as one vmapped pair; each must equal
    # its own AttentionStack + per-arm MLP on its slice of the stacked parameters (the full
    # stack, although PoseHeads computes its last layer for the arm tokens only).
    from ppi_jax import layers
    from ppi_jax.model import PoseHeads

    b, t, length, d = 2, 3, 9, 24
    keys = jax.random.split(jax.random.PRNGKey(3), 4)
    seq = jax.random.normal(keys[0], (b, length, d))
    pos = jax.random.normal(keys[1], (b, length, 3))
    cond = jax.random.normal(keys[2], (b, d))
    heads = PoseHeads(2, d, 4, 16, 4)
    params = heads.init(keys[3], seq, pos, cond, t)["params"]
    # AdaLN starts as the identity (zero init): perturb every parameter so it matters.
    leaves, tree = jax.tree.flatten(params)
    noise = jax.random.split(jax.random.PRNGKey(4), len(leaves))
    params = jax.tree.unflatten(
        tree, [x + 0.1 * jax.random.normal(k, x.shape) for x, k in zip(leaves, noise, strict=True)]
    )
    stack = layers.AttentionStack(2, d, 4, 16)  # the full stack: outputs for every token

    @jax.jit
    def run(p):
        got = heads.apply({"params": p}, seq, pos, cond, t)
        expected = []
        for n in range(2):
            attn = jax.tree.map(lambda a, n=n: a[n], p["attn"])
            attn = layers.full_stack_params(attn)
            out = stack.apply({"params": attn}, seq, pos, cond)
            arm = out[:, : 2 * t].reshape(b, 2, t, d)
            mlp = jax.tree.map(lambda a, n=n: a[n], p["mlp"])
            h = jax.nn.gelu(jnp.einsum("bald,adh->balh", arm, mlp["w1"]) + mlp["b1"][None, :, None])
            expected.append(jnp.einsum("balh,aho->balo", h, mlp["w2"]) + mlp["b2"][None, :, None])
        return got, jnp.stack(expected)

    got, expected = run(params)
    assert got.shape == (2, b, 2, t, 4)
    np.testing.assert_allclose(np.asarray(got), np.asarray(expected), rtol=1e-5, atol=1e-5)
    assert float(jnp.max(jnp.abs(got[0] - got[1]))) > 1e-2  # two distinct heads
