"""MetaWorld batch: goal-visible obs, random resets, success detection, determinism per seed."""
import numpy as np
import pytest

pytest.importorskip("metaworld")
pytest.importorskip("gymnasium")

from prefmmt_jax.envs.metaworld import (GOAL_SLICE, MetaWorldBatch, canonical_metaworld_task,  # noqa: E402
                                        scripted_policy, sub_env_seed)
from prefmmt_jax.errors import PrefMMTInputError  # noqa: E402


@pytest.fixture(scope="module")
def button_batch():
    batch = MetaWorldBatch("button-press", n_envs=2, seed=0)
    yield batch
    batch.close()


def test_obs_has_visible_random_goal(button_batch):
    obs = button_batch.reset(seed=0)
    assert obs.shape == (2, 39) and obs.dtype == np.float64
    goals = obs[:, GOAL_SLICE]
    assert np.all(np.abs(goals).sum(axis=1) > 0.1)               # goal not zeroed
    assert not np.allclose(goals[0], goals[1])                   # sub-envs draw their own goal
    # Every reset draws a new object / goal (_freeze_rand_vec = False).
    assert not np.allclose(button_batch.reset()[:, GOAL_SLICE], goals)
    # Frame stacking: at reset the previous-step copy equals the current 18 values.
    np.testing.assert_array_equal(obs[:, 18:36], obs[:, :18])


def test_determinism_per_seed(button_batch):
    actions = np.random.default_rng(0).uniform(-1, 1, (10, 2, 4))

    def run(seed):
        out = [button_batch.reset(seed=seed)]
        for a in actions:
            out.append(button_batch.step(a)[0])
        return np.stack(out)

    a, b, c = run(7), run(7), run(8)
    np.testing.assert_array_equal(a, b)
    assert not np.allclose(a[0], c[0])
    assert sub_env_seed(7, 0) != sub_env_seed(7, 1) and sub_env_seed(7, 0) == sub_env_seed(7, 0)


def test_scripted_policy_succeeds_and_success_is_episode_max(button_batch):
    # The scripted expert presses the button within ~60 steps (measured 55-57).
    out = button_batch.rollout(scripted_policy("button-press"), seed=3, record=True, max_steps=120)
    np.testing.assert_array_equal(out.success, [1.0, 1.0])
    np.testing.assert_array_equal(out.success, out.successes.max(axis=1))
    assert out.observations.shape == (2, 121, 39) and out.actions.shape == (2, 120, 4)
    np.testing.assert_allclose(out.returns, out.rewards.sum(axis=1))
    np.testing.assert_array_equal(out.lengths, [120, 120])
    assert out.successes[:, 0].max() == 0.0                      # not pressed at the start
    # Doing nothing never succeeds: success is detected, not constant.
    idle = button_batch.rollout(lambda obs: np.zeros((2, 4)), seed=3, max_steps=30)
    np.testing.assert_array_equal(idle.success, [0.0, 0.0])


def test_names_and_bad_input(button_batch):
    assert canonical_metaworld_task("metaworld_sweep-into-v2") == "sweep-into"
    assert canonical_metaworld_task("window-close-v3") == "window-close"
    with pytest.raises(PrefMMTInputError, match="unknown MetaWorld task 'reach-v3'"):
        canonical_metaworld_task("reach-v3")
    button_batch.reset(seed=0)
    with pytest.raises(PrefMMTInputError, match=r"field 'actions'.*\(2, 4\)"):
        button_batch.step(np.zeros((3, 4)))
    assert button_batch.episode_length == 500


@pytest.mark.parametrize("task", ["sweep-into", "drawer-open", "button-press", "window-close"])
def test_lane_replays_alone_and_reset_ignores_history(task):
    """What the parallel data build relies on: lane k of a wide batch is a one-env batch with
    ``first_lane=k``, and a reset depends on the seed only, not on the episodes before it."""
    actions = np.random.default_rng(1).uniform(-1, 1, (25, 2, 4))

    def replay(batch, lanes, seed):
        it = iter(actions[:, lanes])
        return batch.rollout(lambda obs: next(it), seed=seed, record=True, max_steps=25)

    def same(a, b, lane):
        fields = ("observations", "actions", "rewards", "successes")
        return (all(getattr(a, f)[lane].tobytes() == getattr(b, f)[0].tobytes() for f in fields)
                and all(a.render_states[k][lane].tobytes() == b.render_states[k][0].tobytes()
                        for k in a.render_states))

    with MetaWorldBatch(task, 2, seed=0) as wide, MetaWorldBatch(task, 1, seed=0, first_lane=1) as narrow:
        ref = replay(wide, slice(0, 2), seed=7)
        assert same(ref, replay(narrow, slice(1, 2), seed=7), lane=1)
        narrow.rollout(scripted_policy(task), seed=99, max_steps=500)   # a whole other episode first
        narrow.set_first_lane(0)
        assert same(ref, replay(narrow, slice(0, 1), seed=7), lane=0)
        assert not same(ref, replay(narrow, slice(0, 1), seed=8), lane=0)


def test_scripted_policy_keeps_metaworlds_gain_warning_out_of_the_logs():
    """button-press's scripted policy saturates its gain in the first steps, and MetaWorld warns each
    time a process meets it; the scripted policy silences that one warning and no other."""
    import warnings
    from prefmmt_jax.envs.metaworld import make_metaworld_env
    env = make_metaworld_env("button-press", seed=0)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        policy = scripted_policy("button-press")
        obs, _ = env.reset()
        for _ in range(20):
            obs, *_ = env.step(policy(obs[None])[0])
        warnings.warn("another warning", UserWarning)
    messages = [str(w.message) for w in caught]
    assert not any("may be too high" in m for m in messages)
    assert "another warning" in messages


def test_process_workers_give_the_numbers_of_one_process():
    """vectorization="processes" steps consecutive lanes in worker processes in lockstep: the
    episodes (obs, rewards, success, render states), lane shifts and errors are those of "sync"."""
    actions = np.random.default_rng(2).uniform(-1, 1, (30, 5, 4))

    def play(batch, seed):
        it = iter(actions)
        return batch.rollout(lambda obs: next(it), seed=seed, record=True, max_steps=30)

    with MetaWorldBatch("drawer-open", 5, seed=3) as one, \
            MetaWorldBatch("drawer-open", 5, seed=3, vectorization="processes", workers=2) as split:
        assert [b - a for a, b in split.vec.chunks] == [2, 3] or [b - a for a, b in split.vec.chunks] == [3, 2]
        for seed in (7, 8):
            a, b = play(one, seed), play(split, seed)
            for f in ("observations", "actions", "rewards", "successes", "returns", "lengths", "success"):
                assert getattr(a, f).tobytes() == getattr(b, f).tobytes(), f
            assert all(a.render_states[k].tobytes() == b.render_states[k].tobytes() for k in a.render_states)
        one.set_first_lane(4)
        split.set_first_lane(4)
        np.testing.assert_array_equal(one.reset(seed=1), split.reset(seed=1))
        with pytest.raises(PrefMMTInputError, match=r"field 'actions'"):
            split.step(np.zeros((4, 4)))
    with pytest.raises(PrefMMTInputError, match="workers"):
        MetaWorldBatch("drawer-open", 2, vectorization="processes", workers=0)
    with MetaWorldBatch("drawer-open", 2, seed=3, vectorization="processes", workers=2) as split:
        split.vec.procs[1].kill()                 # a worker that dies is named, not waited for
        split.vec.procs[1].join()
        with pytest.raises(RuntimeError, match=r"worker 1 \(lanes \(1, 2\)\) stopped"):
            split.reset(seed=0)
