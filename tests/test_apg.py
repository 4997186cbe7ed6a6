"""The analytic-policy-gradient agent (`sc3jax.agents.apg`, model §6.3): its gradient
against finite differences in float64, its covariance recursion against the
environment's, that it learns, that seed batches equal single runs, and its export."""

import dataclasses
import functools

import chex
import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from sc3jax import agents, env, paper_scenario, schemes
from sc3jax.agents import apg
from sc3jax.deploy.export import export_actor_npz, numpy_actor
from sc3jax.evaluation.evaluate import evaluate, paired_difference
from sc3jax.loop.wrappers import action_to_bandwidth
from sc3jax.schemes import planning

SMALL = {"num_envs": 3, "window": 5, "hidden": 8}


@functools.partial(jax.jit, static_argnums=(1, 2))
def _window(scenario, config, seed=0):
    """(initial train state, window keys) of a small run; the actor in the scenario's
    dtype (Flax initialises float32 parameters). Jitted: op by op it takes seconds."""
    state = apg.init_state(jax.random.key(seed), scenario, config)
    dtype = scenario.P1.dtype
    state = state.replace(actor_params=jax.tree.map(lambda p: p.astype(dtype), state.actor_params))
    keys = jax.random.split(jax.random.key(seed + 1), config.batch_size)
    return state, keys.reshape(config.window, config.num_envs)


@pytest.mark.parametrize(
    "mode", ["innovation", pytest.param("second_moment", marks=pytest.mark.slow)]
)  # the second mode compiles the window again
def test_window_gradient_matches_finite_differences(x64, mode):
    """d(window loss)/dθ along a random direction equals the central difference, float64:
    the gradient is exact, through P, the simulated x̂ and every later allocation."""
    s = paper_scenario(B_max=30e3, dtype=jnp.float64, signal_variance=mode)
    config = apg.APGConfig(total_steps=15, normalize_obs=False, **SMALL)
    state, keys = _window(s, config)
    direction = jax.tree.map(
        lambda p: jax.random.normal(jax.random.key(7), p.shape, p.dtype), state.actor_params
    )

    def loss(params):
        return apg.window_loss(params, state.obs_stats, state.env_state, keys, s, config)[0]

    # one compiled program gives the gradient and the losses of the central difference
    loss_and_grad = jax.jit(jax.value_and_grad(loss))

    def loss_along(step: float) -> jax.Array:
        shifted = jax.tree.map(lambda p, d: p + step * d, state.actor_params, direction)
        return loss_and_grad(shifted)[0]

    grad = loss_and_grad(state.actor_params)[1]
    analytic = sum(jnp.vdot(g, d) for g, d in
                   zip(jax.tree.leaves(grad), jax.tree.leaves(direction), strict=True))  # fmt: skip
    eps = 1e-6
    numeric = (loss_along(eps) - loss_along(-eps)) / (2 * eps)
    assert abs(float(analytic)) > 1e-3  # the allocation matters
    np.testing.assert_allclose(float(analytic), float(numeric), rtol=1e-7)


def test_differentiable_covariance_is_the_environments(x64):
    """The P that `differentiable_cycle` carries equals the environment's own Kalman
    recursion (`env.step_bandwidth`), and a reset episode gets P₁."""
    s = paper_scenario(B_max=40e3, dtype=jnp.float64)
    config = apg.APGConfig(total_steps=15, normalize_obs=False, **SMALL)
    state, keys = _window(s, config)
    env_state = state.env_state

    @jax.jit
    def both(env_state, keys_t):
        ours, record = jax.vmap(apg.differentiable_cycle, in_axes=(None, None, 0, 0, None, None))(
            state.actor_params, state.obs_stats, keys_t, env_state, s, config
        )
        obs = jax.vmap(env.observe, in_axes=(0, None))(env_state, s)
        action = apg.actor_action(state.actor_params, obs, state.obs_stats, config, s)
        B = action_to_bandwidth(action, s.B_max)
        theirs = jax.vmap(env.step_bandwidth, in_axes=(0, 0, 0, None))(
            jax.vmap(lambda k: jax.random.split(k)[0])(keys_t), env_state, B, s
        )[0]
        return ours, record, theirs

    for t in range(config.window):
        ours, record, theirs = both(env_state, keys[t])
        done = np.asarray(record["done"])
        want = np.where(done[:, None, None], np.asarray(s.P1), np.asarray(theirs.P))
        np.testing.assert_allclose(np.asarray(ours.P), want, rtol=1e-9, atol=1e-12)
        env_state = ours


def test_non_finite_gradient_skips_the_step():
    """A NaN gradient leaves the parameters as they were (optax.apply_if_finite); a
    finite one moves them."""
    tx = apg.make_optimizer(apg.APGConfig(total_steps=15, **SMALL))
    params = {"w": jnp.ones(3)}
    opt_state = tx.init(params)
    updates, opt_state = tx.update({"w": jnp.array([1.0, jnp.nan, 0.0])}, opt_state, params)
    assert np.all(np.asarray(updates["w"]) == 0)
    updates, _ = tx.update({"w": jnp.ones(3)}, opt_state, params)
    assert np.all(np.asarray(updates["w"]) < 0)


@pytest.mark.parametrize(("distill_steps", "distill_epochs"), [(0, 1), (2, 1), (2, 3)])
def test_annealed_step_size_falls_linearly_to_zero(distill_steps, distill_epochs):
    """With a constant gradient Adam's bias-corrected step is −lr·sign(g), so under
    `anneal_lr` the k-th update is −lr (1 − k/N) over N = distill steps × epochs +
    gradient steps, and 0 from there on; without it every update is −lr."""
    base = {"total_steps": 4 * 15, "learning_rate": 0.1, "distill_steps": distill_steps,
            "distill_epochs": distill_epochs}  # fmt: skip
    config = apg.APGConfig(anneal_lr=True, **base, **SMALL)
    total = distill_steps * distill_epochs + config.num_updates
    assert config.optimizer_steps == total
    params = {"w": jnp.ones(2)}
    for anneal, expected in ((True, [0.1 * (1 - k / total) for k in range(total + 2)]),
                             (False, [0.1] * (total + 2))):  # fmt: skip
        tx = apg.make_optimizer(dataclasses.replace(config, anneal_lr=anneal))
        opt_state = tx.init(params)
        steps = []
        for _ in expected:
            updates, opt_state = tx.update({"w": jnp.array([2.0, -3.0])}, opt_state, params)
            steps.append(np.asarray(updates["w"]))
        np.testing.assert_allclose(
            np.stack(steps), np.outer(np.maximum(expected, 0.0), [-1.0, 1.0]), atol=1e-6
        )


def test_config_is_checked():
    with pytest.raises(ValueError, match=r"APGConfig.window: must be an int >= 1"):
        apg.APGConfig(window=0)
    with pytest.raises(ValueError, match=r"APGConfig.total_steps: must be >= num_envs"):
        apg.APGConfig(total_steps=10, num_envs=4, window=4)
    with pytest.raises(ValueError, match=r"APGConfig.learning_rate"):
        apg.APGConfig(learning_rate=float("nan"))
    with pytest.raises(ValueError, match=r"APGConfig.distill_steps: must be an int >= 0"):
        apg.APGConfig(distill_steps=-1)
    with pytest.raises(ValueError, match=r"APGConfig.distill_epochs: must be an int >= 1"):
        apg.APGConfig(distill_epochs=0)
    with pytest.raises(ValueError, match=r"APGConfig.anneal_lr"):
        apg.APGConfig(anneal_lr=1)
    for teacher in ("prescient", "nope", 3):  # a bound plans whole episodes: no teacher
        with pytest.raises(ValueError, match=r"APGConfig.teacher: must be a causal"):
            apg.APGConfig(teacher=teacher)


@pytest.mark.slow  # compiles a trainer of its own
def test_progress_line(capfd):
    """progress_every=1 prints the host progress line (steps of the total, mean cost)."""
    config = apg.APGConfig(total_steps=2 * 32, num_envs=4, window=8, hidden=8, progress_every=1)
    agents.train(jax.random.key(0), paper_scenario(), config, agents.FAST_COMPILE)
    out = capfd.readouterr().out
    assert "[apg]" in out and "/64 env-steps" in out and "mean cost" in out


@pytest.fixture(scope="module")
def trained():
    """A tiny-budget APG agent at 50 kHz (30 gradient steps of 16 envs × 16 cycles)."""
    s = paper_scenario(B_max=50e3)
    config = apg.APGConfig(total_steps=30 * 256, num_envs=16, window=16)
    state, metrics = agents.train(jax.random.key(0), s, config, agents.FAST_COMPILE)
    return s, config, state, metrics


def test_learns_to_beat_equal_on_a_tiny_budget(trained):
    """After 7680 env steps the deterministic actor beats the equal split on 300 common-
    random-number episodes (paired 95% CI below 0); its training metrics are finite."""
    s, config, state, metrics = trained
    assert metrics["expected_cost"].shape == (config.num_updates,)
    assert np.all(np.isfinite(np.asarray(metrics["expected_cost"])))
    assert float(np.sum(metrics["skipped"])) == 0
    assert int(metrics["env_steps"][-1]) == config.num_updates * config.batch_size
    key = jax.random.key(11)
    mine = evaluate(s, agents.as_scheme(state, config, "apg"), key, 300)
    diff = paired_difference(mine, evaluate(s, "equal", key, 300))
    assert diff.diff_mean + diff.diff_ci95 < 0, diff


def test_export_matches_the_actor_with_normalisation(tmp_path, trained):
    """The NumPy forward pass of the exported actor (trunk, head, observation statistics)
    matches `policy_action`."""
    s, config, state, _ = trained
    obs = jax.jit(jax.vmap(env.observe, in_axes=(0, None)))(state.env_state, s)
    act = numpy_actor(export_actor_npz(state, config, tmp_path / "apg.npz"))
    assert (act.agent, act.action_dim) == ("apg", s.num_sensors)
    want = np.asarray(jax.jit(agents.make_actor(state, config))(obs))
    np.testing.assert_allclose(act(tuple(np.asarray(x) for x in obs)), want, atol=1e-5)
    assert float(np.max(np.abs(np.asarray(state.obs_stats.var.cov) - 1))) > 1e-3  # were used


@pytest.mark.slow  # compiles the seed-batched trainer
def test_vmapped_seeds_equal_single_runs():
    """`train_many` over 2 seeds gives each seed's `train` metrics and actor."""
    s = paper_scenario(B_max=40e3)
    config = apg.APGConfig(total_steps=4 * 64, num_envs=8, window=8, hidden=16)
    keys = jax.random.split(jax.random.key(5), 2)
    states, many = agents.train_many(keys, s, config, agents.FAST_COMPILE)
    for i in range(2):
        state, one = agents.train(keys[i], s, config, agents.FAST_COMPILE)
        for name in one:
            np.testing.assert_allclose(many[name][i], one[name], rtol=1e-5, atol=1e-6)
        for a, b in zip(jax.tree.leaves(agents.select_agent(states, i).actor_params),
                        jax.tree.leaves(state.actor_params), strict=True):  # fmt: skip
            np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-6)


def _share_error(state, scenario, config, teacher, key):
    """Mean L1 distance between the actor's and the teacher's shares on the states a
    fresh window of the actor visits (held out: keys no training step used)."""
    keys = jax.random.split(key, config.batch_size).reshape(config.window, config.num_envs)
    _, (_, records) = apg.window_loss(state.actor_params, state.obs_stats, state.env_state,
                                      keys, scenario, config)  # fmt: skip
    flat = jax.tree.map(lambda x: x.reshape((-1,) + x.shape[2:]), records)
    action = apg.actor_action(state.actor_params, flat["obs"], state.obs_stats, config, scenario)
    mine = action_to_bandwidth(action, 1.0)
    B = jax.vmap(schemes.get_scheme(teacher), in_axes=(0, 0, None))(
        jax.random.split(key, config.batch_size), flat["state"], scenario
    )
    return float(jnp.mean(jnp.sum(jnp.abs(mine - planning.bandwidth_shares(B)), axis=-1)))


@pytest.mark.slow  # compiles the DAgger step with greedy as the teacher
def test_distilled_actor_reproduces_the_teacher_on_held_out_states():
    """100 DAgger steps with greedy as the teacher: on states the distilled actor visits
    under fresh keys its shares are within 0.3 (mean L1 over the K shares; the fresh
    actor, the equal split, is 0.86 away) of greedy's; a bound cannot teach."""
    s = paper_scenario(B_max=50e3)
    config = apg.APGConfig(total_steps=16 * 8, num_envs=16, window=8, learning_rate=3e-3)
    state, metrics = apg.distill(jax.random.key(0), s, config, teacher="greedy", updates=100)
    loss = np.asarray(metrics["distill_loss"])
    assert loss.shape == (100,) and loss[-5:].mean() < 0.5 * loss[:5].mean()
    fresh = apg.init_state(jax.random.key(0), s, config)
    held_out = jax.random.key(99)
    before = _share_error(fresh, s, config, "greedy", held_out)
    after = _share_error(state, s, config, "greedy", held_out)
    assert after < 0.3 and after < 0.4 * before, (before, after)
    tuned, _ = apg.fine_tune(state, s, config)
    assert int(tuned.update) == config.num_updates
    with pytest.raises(ValueError, match="teacher: must be a causal scheme"):
        apg.distill(jax.random.key(0), s, config, teacher="prescient", updates=1)


def test_each_dagger_step_takes_distill_epochs_adam_steps():
    """`distill_epochs`: E Adam steps on each DAgger step's labels (optax's Adam count), the
    loss recorded before the first of them finite."""
    s = paper_scenario(B_max=50e3)
    config = apg.APGConfig(total_steps=8 * 4, num_envs=8, window=4, distill_epochs=3)
    state, metrics = apg.distill(jax.random.key(0), s, config, teacher="greedy", updates=2)
    [(_, count)] = optax.tree_utils.tree_get_all_with_path(state.opt_state, "count")
    assert int(count) == 3 * 2
    assert metrics["distill_loss"].shape == (2,) and np.isfinite(metrics["distill_loss"]).all()


@pytest.mark.slow  # compiles two distillations (1 and 4 epochs)
def test_more_epochs_per_dagger_step_fit_the_teacher_closer_per_label():
    """`distill_epochs`: E Adam steps on each DAgger step's labels. A step's loss is
    recorded before its first Adam step, on states the actor has not been fitted to (a
    held-out measure): equal for 1 and 4 epochs at step 0 (the same fresh actor and
    labels), and after the same 10 steps (as many teacher labels) at most half with 4."""
    s = paper_scenario(B_max=50e3)
    config = apg.APGConfig(total_steps=8 * 4, num_envs=8, window=4)
    losses = []
    for epochs in (1, 4):
        tuned = dataclasses.replace(config, distill_epochs=epochs)
        _, metrics = apg.distill(jax.random.key(0), s, tuned, teacher="greedy", updates=10)
        losses.append(np.asarray(metrics["distill_loss"]))
    # Two programs (1 and 4 epochs) round differently: 1.2e-4 apart on an AMD EPYC;
    # another key's labels move this loss by about 3 %.
    np.testing.assert_allclose(losses[0][0], losses[1][0], rtol=1e-3)
    assert losses[1][-3:].mean() < 0.5 * losses[0][-3:].mean(), losses


@pytest.mark.slow  # compiles the distillation (greedy teacher), the trainer and its segments
def test_a_distilling_config_trains_as_distill_then_fine_tune(tmp_path):
    """`APGConfig(distill_steps=N)`: `train` = `distill` (N DAgger steps) then `fine_tune`,
    its env steps counted from the distillation's, and `sc3jax train`'s segmented trainer
    starts from the same distilled actor (a resumed run restores it, never re-distils)."""
    from sc3jax.evaluation import trainer

    s = paper_scenario(B_max=50e3, horizon=20)
    config = apg.APGConfig(total_steps=4 * 64, num_envs=8, window=8, distill_steps=3,
                           teacher="greedy")  # fmt: skip
    key = jax.random.key(4)
    state, metrics = agents.train(key, s, config)
    distilled, _ = apg.distill(key, s, config, "greedy", 3)
    tuned, tuned_metrics = apg.fine_tune(distilled, s, config)
    # one program against two: float32 rounding (2e-6 relative measured on jax 0.10.2)
    chex.assert_trees_all_close(state.actor_params, tuned.actor_params, rtol=1e-5, atol=1e-7)
    np.testing.assert_array_equal(metrics["env_steps"], (np.arange(4) + 4) * 64)
    np.testing.assert_allclose(metrics["cost"], tuned_metrics["cost"], rtol=1e-6)
    fresh, _ = agents.train(key, s, dataclasses.replace(config, distill_steps=0))
    assert not np.allclose(fresh.actor_params["params"]["head"]["out"]["kernel"],
                           state.actor_params["params"]["head"]["out"]["kernel"])  # fmt: skip
    plan = trainer.SegmentPlan(checkpoint_every=2, eval_episodes=0, tensorboard=False)
    run = trainer.train_in_segments(tmp_path, key[None], s, config, plan)
    np.testing.assert_allclose(run.metrics["cost"][0], metrics["cost"], rtol=1e-5)
    again = trainer.train_in_segments(tmp_path, key[None], s, config, plan, resume=True)
    assert again.resumed_from == 4
    chex.assert_trees_all_close(again.states.actor_params, run.states.actor_params, rtol=0)
