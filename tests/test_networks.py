"""Actor-critic networks (sc3jax.agents.networks, model §4, §6; paper Fig. 3)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sc3jax.agents import networks
from sc3jax.loop import env
from sc3jax.loop import scenario as sc

#: The networks that read the observation groups (the token network: tests/test_tokens.py).
OBSERVATION_NETWORKS = ("three_path", "mlp")

SIZES = (4, 4, 10)
K = 4
# Jitted (one compile each) rather than op-by-op: keeps the suite fast.
init_params = jax.jit(networks.init_params, static_argnums=(1, 2, 3))
apply = jax.jit(networks.apply, static_argnums=(2, 3))


def _obs(batch: tuple[int, ...] = ()) -> env.Observation:
    key = jax.random.key(1)
    return env.Observation(
        *(
            jax.random.normal(k, batch + (s,))
            for k, s in zip(jax.random.split(key, 3), SIZES, strict=True)
        )
    )


def _kernels(params, name):
    return params["params"][name]


def _singular_values(W) -> np.ndarray:
    return np.linalg.svd(np.asarray(W, np.float64), compute_uv=False)


@pytest.mark.parametrize("network", OBSERVATION_NETWORKS)
@pytest.mark.parametrize("batch", [(), (3, 5)])
def test_output_shapes(network, batch):
    params = init_params(jax.random.key(0), network, SIZES, K)
    mean, log_std, value = apply(params, _obs(batch), network, K)
    assert mean.shape == batch + (K,)
    assert log_std.shape == (K,)
    assert value.shape == batch
    assert np.all(np.isfinite(mean)) and np.all(np.isfinite(value))


def test_three_path_param_tree():
    params = init_params(jax.random.key(0), "three_path", SIZES, K)
    p = params["params"]
    assert set(p) == {
        "path_channel", "path_xhat", "path_cov", "merge", "residual", "actor", "critic", "log_std",
    }  # fmt: skip
    for name, fan_in in zip(("path_channel", "path_xhat", "path_cov"), SIZES, strict=True):
        assert p[name]["kernel"].shape == (fan_in, 64)
    assert p["merge"]["kernel"].shape == (3 * 64, 64)
    assert set(p["residual"]) == {"dense_0", "dense_1"}
    assert p["residual"]["dense_0"]["kernel"].shape == (64, 64)
    for head, out in (("actor", K), ("critic", 1)):
        assert set(p[head]) == {"hidden_0", "hidden_1", "out"}
        assert p[head]["hidden_0"]["kernel"].shape == (64, 64)
        assert p[head]["out"]["kernel"].shape == (64, out)
    # It is a plain pytree (jit/vmap/optax friendly).
    leaves = jax.tree.leaves(params)
    assert all(isinstance(x, jax.Array) for x in leaves)
    assert networks.num_params(params) == sum(x.size for x in leaves)


def test_mlp_param_tree_sb3_like():
    params = init_params(jax.random.key(0), "mlp", SIZES, K)
    p = params["params"]
    assert set(p) == {"actor", "critic", "log_std"}
    assert p["actor"]["hidden_0"]["kernel"].shape == (sum(SIZES), 64)
    assert p["critic"]["out"]["kernel"].shape == (64, 1)


@pytest.mark.parametrize("network", OBSERVATION_NETWORKS)
def test_orthogonal_init_gains_and_zero_biases(network):
    params = init_params(jax.random.key(3), network, SIZES, K)
    p = params["params"]
    np.testing.assert_array_equal(p["log_std"], np.zeros(K))
    for path, leaf in jax.tree_util.tree_leaves_with_path(p):
        names = [k.key for k in path]
        if names[-1] == "bias":
            np.testing.assert_array_equal(leaf, 0.0)
        if names[-1] != "kernel":
            continue
        sv = _singular_values(leaf)
        if names[0] == "actor" and names[1] == "out":
            gain = 0.01
        elif names[0] == "critic" and names[1] == "out":
            gain = 1.0
        else:
            gain = np.sqrt(2.0)
        # Orthogonal (semi-orthogonal for non-square kernels) times the gain.
        np.testing.assert_allclose(sv, gain, rtol=1e-4, err_msg="/".join(names))
    assert np.abs(p["actor"]["out"]["kernel"]).max() < 0.01


#: A wide kernel and a column in the fast tier, the other shapes in the slow one (each
#: shape is a compilation of both initializers).
_SLOW_SHAPES = [pytest.param(shape, marks=pytest.mark.slow)
                for shape in [(64, 64), (10, 64), (192, 64), (3, 2)]]  # fmt: skip


@pytest.mark.parametrize("shape", [(4, 64), (64, 1), *_SLOW_SHAPES])
def test_orthogonal_matches_jax_initializer(shape):
    """Same key, same matrix as jax.nn.initializers.orthogonal (unique QR with diag R > 0),
    and orthonormal columns (rows, for a wide kernel) to float32 rounding."""
    for seed, gain in ((0, 1.0), (1, np.sqrt(2.0)), (2, 0.01)):
        key = jax.random.key(seed)
        ours = jax.jit(lambda k, g=gain: networks.orthogonal(g)(k, shape))(key)
        ref = jax.nn.initializers.orthogonal(gain)(key, shape)
        np.testing.assert_allclose(ours / gain, ref / gain, atol=1e-5)
        W = np.asarray(ours, np.float64) / gain
        gram = W.T @ W if shape[0] >= shape[1] else W @ W.T
        np.testing.assert_allclose(gram, np.eye(min(shape)), atol=1e-5)


def test_orthogonal_runs_vmapped_over_many_layers():
    """A vmapped program with several initialisations at once (as `train_many` runs):
    the shape of the jaxlib 0.10 LAPACK-QR deadlock that `networks.orthogonal` avoids."""
    keys = jax.random.split(jax.random.key(0), 2)
    init = jax.jit(jax.vmap(lambda k: [networks.orthogonal(1.0)(kk, (64, 64))
                                       for kk in jax.random.split(k, 12)]))  # fmt: skip
    layers = init(keys)
    assert len(layers) == 12 and layers[0].shape == (2, 64, 64)
    assert not np.allclose(layers[0][0], layers[0][1])
    with pytest.raises(ValueError, match="2-D"):
        networks.orthogonal(1.0)(keys[0], (4, 4, 4))


def test_initial_policy_is_near_equal_split():
    """Policy head gain 0.01: the initial mean action is ≈ 0, i.e. ≈ equal allocation."""
    params = init_params(jax.random.key(0), "three_path", SIZES, K)
    s = sc.paper_scenario()
    reset = jax.jit(jax.vmap(env.reset, (0, None)))
    _, obs = reset(jax.random.split(jax.random.key(0), 64), s)
    mean, _, _ = apply(params, obs, "three_path", K)
    assert np.abs(mean).max() < 0.1


def test_residual_block_formula():
    block = networks.ResidualBlock(8)
    x = jax.random.normal(jax.random.key(0), (5, 8))
    v = block.init(jax.random.key(1), x)
    d0, d1 = v["params"]["dense_0"], v["params"]["dense_1"]
    inner = jnp.tanh(x @ d0["kernel"] + d0["bias"])
    expect = jnp.tanh(x + inner @ d1["kernel"] + d1["bias"])
    np.testing.assert_allclose(block.apply(v, x), expect, rtol=1e-6, atol=1e-6)


def test_three_path_uses_each_group_through_its_own_path():
    """Zeroing one path's kernel removes exactly that group's influence."""
    params = init_params(jax.random.key(0), "three_path", SIZES, K)
    p = jax.tree.map(lambda x: x, params)
    p["params"]["path_xhat"]["kernel"] = jnp.zeros_like(p["params"]["path_xhat"]["kernel"])
    o1 = _obs((3,))
    o2 = o1._replace(xhat=o1.xhat + 5.0)
    m1, _, v1 = apply(p, o1, "three_path", K)
    m2, _, v2 = apply(p, o2, "three_path", K)
    np.testing.assert_allclose(m1, m2)
    np.testing.assert_allclose(v1, v2)
    m3, _, _ = apply(params, o2, "three_path", K)
    assert not np.allclose(m1, m3)


def test_unknown_network():
    with pytest.raises(ValueError, match="network"):
        networks.make_network("cnn", K)


def test_trunk_is_the_three_path_extractor():
    """The off-policy `Trunk` is the same three-path extractor as PPO's (same layer names
    under trunk/, same features for the same weights)."""
    trunk = networks.Trunk(64)
    obs = _obs((3,))
    v = jax.jit(trunk.init)(jax.random.key(0), obs)
    assert set(v["params"]) == {"path_channel", "path_xhat", "path_cov", "merge", "residual"}
    ppo_params = init_params(jax.random.key(0), "three_path", SIZES, K)["params"]
    for name, tree in v["params"].items():
        assert jax.tree.structure(tree) == jax.tree.structure(ppo_params[name]), name
    # PPO's weights in the trunk: the features feed PPO's actor head to PPO's mean
    features = jax.jit(trunk.apply)({"params": {k: ppo_params[k] for k in v["params"]}}, obs)
    head = networks.MLPHead((64, 64), K, networks.POLICY_GAIN)
    mean = jax.jit(head.apply)({"params": ppo_params["actor"]}, features)
    want, _, _ = apply({"params": ppo_params}, obs, "three_path", K)
    np.testing.assert_allclose(mean, want, rtol=1e-5, atol=1e-6)
