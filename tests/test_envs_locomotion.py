"""MJX hopper / walker2d: parity with gymnasium's CPU MuJoCo, wrappers, termination, auto-reset.

Each jitted function is compiled once per module (MJX compiles in ~20 s per function on CPU).
"""
import functools

import numpy as np
import pytest

jax = pytest.importorskip("jax")
pytest.importorskip("mujoco.mjx")
gym = pytest.importorskip("gymnasium")
import jax.numpy as jnp  # noqa: E402

from prefmmt_jax.envs import AutoReset, EpisodeLimit, VmapWrapper, make_env  # noqa: E402
from prefmmt_jax.envs.base import MjxSolverConfig, contact_slots_per_lane  # noqa: E402
from prefmmt_jax.envs.locomotion import gymnasium_asset, make_locomotion  # noqa: E402
from prefmmt_jax.errors import PrefMMTInputError  # noqa: E402

PARITY_STEPS = 60
# Max abs error over 60 open-loop steps of random actions. Measured: hopper ~1e-5, walker2d ~4e-4
# (float32 MJX vs float64 MuJoCo C; the walker's velocities reach ~10).
PARITY_TOL = {"hopper": 1e-3, "walker2d": 3e-3}
GYM_IDS = {"hopper": "Hopper-v5", "walker2d": "Walker2d-v5"}


def _rollout_fn(env):
    """``roll(qpos, qvel, actions) -> (obs_0, (obs, reward, done) per step)``, open loop, jitted."""
    @jax.jit
    def roll(qpos, qvel, actions):
        state = env.reset_to(qpos, qvel, jax.random.PRNGKey(0))

        def body(s, a):
            s = env.step(s, a)
            return s, (s.obs, s.reward, s.done)

        return state.obs, jax.lax.scan(body, state, actions)[1]

    return roll


@functools.lru_cache(maxsize=None)
def _parity_rollout(name):
    """The default env's rollout, compiled once a process (the line-search test reuses hopper's)."""
    return _rollout_fn(make_env(name))


def _parity_inputs(env):
    """A start near the env's initial pose and PARITY_STEPS random actions."""
    rng = np.random.default_rng(123)
    qpos = np.asarray(env.init_qpos) + rng.uniform(-5e-3, 5e-3, env.nq)
    qvel = rng.uniform(-5e-3, 5e-3, env.nv)
    return qpos, qvel, rng.uniform(-1, 1, (PARITY_STEPS, env.action_size))


@pytest.mark.slow
@pytest.mark.parametrize("name", ["hopper", "walker2d"])
def test_parity_with_gymnasium_v5_in_v3_mode(name):
    env = make_env(name)
    # v5 defaults equal v3's task settings (terminate_when_unhealthy, x excluded from obs, healthy
    # ranges, ctrl cost, noise); the XML is gymnasium's v3-physics model (walker2d.xml, not _v5).
    ref = gym.make(GYM_IDS[name], xml_file=gymnasium_asset(env.config.xml_file),
                   terminate_when_unhealthy=True, exclude_current_positions_from_observation=True).unwrapped
    ref.reset(seed=0)
    np.testing.assert_array_equal(ref.init_qpos, np.asarray(env.init_qpos))
    np.testing.assert_array_equal(ref.init_qvel, 0.0)
    qpos, qvel, actions = _parity_inputs(env)

    obs0, (obs, rew, done) = jax.device_get(
        _parity_rollout(name)(*(jnp.asarray(x, jnp.float32) for x in (qpos, qvel, actions))))

    ref.set_state(qpos, qvel)
    np.testing.assert_allclose(obs0, ref._get_obs(), atol=1e-6)
    ref_obs, ref_rew, ref_done = [], [], []
    for a in actions:
        o, r, terminated, _, info = ref.step(a)
        # v5 pays the healthy bonus only while healthy; v3 (ours) pays it on every step.
        ref_obs.append(o); ref_rew.append(r + (1.0 - info["reward_survive"])); ref_done.append(terminated)
    tol = PARITY_TOL[name]
    assert obs.shape == (PARITY_STEPS, env.observation_size) == (PARITY_STEPS, ref.observation_space.shape[0])
    np.testing.assert_allclose(obs, np.array(ref_obs), atol=tol, rtol=0)
    np.testing.assert_allclose(rew, np.array(ref_rew), atol=tol, rtol=0)
    np.testing.assert_array_equal(done > 0, np.array(ref_done))


LIMIT = 5


@pytest.fixture(scope="module")
def hopper_scenario():
    """Hopper with a 5-step limit and auto-reset; one jitted scenario, compiled once (MJX compiles
    slowly on CPU; the unbatched program compiles ~1.5x faster than the vmapped one, whose
    execution evaluation.py's tests cover): reset, optionally make the hopper unhealthy
    (torso z = 0.5 < 0.7), then LIMIT zero-action steps, recording every state."""
    base = make_locomotion("hopper")
    env = AutoReset(EpisodeLimit(base, LIMIT))

    @jax.jit
    def scenario(key, fall):
        s0 = env.reset(key)
        z = jnp.where(fall, 0.5, s0.pipeline_state.qpos[1])
        s = s0.replace(pipeline_state=s0.pipeline_state.replace(qpos=s0.pipeline_state.qpos.at[1].set(z)))

        def body(s, _):
            s = env.step(s, jnp.zeros((base.action_size,)))
            return s, s

        return s0, jax.lax.scan(body, s, None, length=LIMIT)[1]

    runs = {fall: jax.device_get(scenario(jax.random.PRNGKey(0), fall)) for fall in (True, False)}
    return base, env, scenario, runs


def test_sizes_through_the_wrappers():
    """The wrappers report the env's sizes (their shapes under vmap: test_envs_wrappers.py)."""
    env = VmapWrapper(AutoReset(EpisodeLimit(make_locomotion("hopper"), LIMIT)), batch_size=4)
    assert env.observation_size == 11 and env.action_size == 3 and env.episode_length == LIMIT
    w = make_locomotion("walker2d")
    assert (w.observation_size, w.action_size, w.episode_length) == (17, 6, 1000)


@pytest.mark.slow
def test_reset_noise_and_determinism(hopper_scenario):
    base, _, scenario, runs = hopper_scenario
    s, traj = runs[False]
    assert s.obs.shape == (11,) and int(s.info["steps"]) == 0 and float(s.truncated) == 0.0
    # Reset noise U(-5e-3, 5e-3) around qpos0 (z = 1.25), qvel around 0; obs = qpos[1:] + qvel.
    dq = np.asarray(s.pipeline_state.qpos) - np.asarray(base.init_qpos)
    assert np.all(np.abs(dq) <= 5e-3) and np.abs(dq).max() > 1e-4
    assert np.all(np.abs(np.asarray(s.pipeline_state.qvel)) <= 5e-3)
    np.testing.assert_array_equal(s.obs, np.concatenate([s.pipeline_state.qpos[1:], s.pipeline_state.qvel]))
    assert traj.obs.shape == (LIMIT, 11) and np.all(np.isfinite(traj.obs))
    again_s, again_traj = jax.device_get(scenario(jax.random.PRNGKey(0), False))
    np.testing.assert_array_equal(again_s.obs, s.obs)
    np.testing.assert_array_equal(again_traj.obs, traj.obs)
    other_s, _ = scenario(jax.random.PRNGKey(1), False)
    assert not np.allclose(other_s.obs, s.obs)
    # Zero action: reward = forward velocity + 1 (healthy bonus) - 0 control cost.
    np.testing.assert_allclose(traj.reward, traj.metrics["x_velocity"] + 1.0, atol=1e-5)


@pytest.mark.slow
def test_termination_and_auto_reset_keep_final_obs(hopper_scenario):
    *_, runs = hopper_scenario
    s, traj = runs[True]
    # Step 1: the hopper at z = 0.5 terminates (not truncated) and auto-resets.
    assert float(traj.done[0]) == 1.0 and float(traj.truncated[0]) == 0.0
    final = traj.info["final_obs"][0]
    assert final[0] < 0.7                                 # the fallen obs is kept (obs[0] = z)
    assert abs(float(traj.obs[0, 0]) - 1.25) < 6e-3       # restarted near qpos0
    assert int(traj.info["steps"][0]) == 0
    assert not np.array_equal(traj.info["rng"][0], s.info["rng"])   # the carried key was consumed
    # The new episode is healthy and counts from 0; final_obs == obs while nothing ends.
    np.testing.assert_array_equal(traj.done[1:], np.zeros(LIMIT - 1))
    np.testing.assert_array_equal(traj.info["steps"][1:], np.arange(1, LIMIT))
    np.testing.assert_array_equal(traj.info["final_obs"][1:], traj.obs[1:])
    np.testing.assert_array_equal(traj.truncated, np.zeros(LIMIT))   # restarted at step 1: no limit hit


@pytest.mark.slow
def test_time_limit_truncates_and_resets(hopper_scenario):
    *_, runs = hopper_scenario
    s, traj = runs[False]
    # Standing still for LIMIT steps is healthy; truncated exactly at step LIMIT, then reset.
    np.testing.assert_array_equal(traj.done, np.zeros(LIMIT))
    np.testing.assert_array_equal(traj.truncated, [0.0] * (LIMIT - 1) + [1.0])
    np.testing.assert_array_equal(traj.info["steps"], list(range(1, LIMIT)) + [0])
    np.testing.assert_array_equal(traj.info["rng"][-2], s.info["rng"])    # key untouched until the reset
    final, obs = traj.info["final_obs"][-1], traj.obs[-1]
    assert not np.allclose(final, obs)                    # final obs kept, obs is the new episode
    assert np.abs(final - traj.obs[-2]).max() < 0.5       # ... and continues the old one


def test_registry_names_and_bad_input():
    from prefmmt_jax.envs.registry import canonical_task, list_tasks, register, task_kind

    assert canonical_task("hopper-medium-replay-v2") == "hopper"
    assert canonical_task("walker2d-medium-expert-v2") == "walker2d"
    assert canonical_task("antmaze-large-play-v2") == "antmaze-large"
    assert canonical_task("antmaze-medium-diverse-v2") == "antmaze-medium"
    assert canonical_task("metaworld_sweep-into-v2") == "sweep-into"
    assert canonical_task("drawer-open-v3") == "drawer-open"
    assert task_kind("button-press") == "metaworld" and task_kind("hopper") == "mjx"
    assert {"hopper", "walker2d", "antmaze-medium", "antmaze-large"} <= set(list_tasks("mjx"))
    with pytest.raises(PrefMMTInputError, match="unknown task 'halfcheetah-medium-v2'"):
        canonical_task("halfcheetah-medium-v2")
    with pytest.raises(PrefMMTInputError, match="already registered"):
        register("hopper", "prefmmt_jax.envs.locomotion:make_locomotion")
    with pytest.raises(PrefMMTInputError, match="field 'solver'"):
        make_locomotion("hopper", solver=MjxSolverConfig(solver="pgs-typo"))
    with pytest.raises(PrefMMTInputError, match="field 'overrides'"):
        make_locomotion("hopper", episode_lenght=10)


def test_solver_settings_reach_the_model():
    env = make_locomotion("hopper", solver=MjxSolverConfig(solver="cg", iterations=4, ls_iterations=8,
                                                           disableflags=("eulerdamp",), contacts="floor_only"))
    import mujoco

    m = env.mj_model
    assert m.opt.solver == mujoco.mjtSolver.mjSOL_CG and m.opt.iterations == 4 and m.opt.ls_iterations == 8
    assert m.opt.disableflags & mujoco.mjtDisableBit.mjDSBL_EULERDAMP
    floor = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "floor")
    robot = [g for g in range(m.ngeom) if g != floor]
    assert all(m.geom_conaffinity[g] == 0 and m.geom_contype[g] == 1 for g in robot)
    assert m.geom_contype[floor] == 0 and m.geom_conaffinity[floor] == 1
    default = make_locomotion("hopper").mj_model
    assert default.opt.iterations == 100 and default.opt.solver == mujoco.mjtSolver.mjSOL_NEWTON
    assert default.opt.ls_iterations == 8   # ours; None keeps the XML's 50
    assert make_locomotion("hopper", solver=MjxSolverConfig(ls_iterations=None)).mj_model.opt.ls_iterations == 50
    assert abs(make_locomotion("walker2d").dt - 0.008) < 1e-12
    for lanes in (0, 2.5):
        with pytest.raises(PrefMMTInputError, match="warp_lanes") as err:
            make_locomotion("hopper", solver=MjxSolverConfig(impl="warp", warp_lanes=lanes))
        assert err.value.field == "warp_lanes"


def test_warp_contact_buffer_holds_every_pose():
    """The Warp backend shares one contact buffer among lanes, sized per lane by
    `contact_slots_per_lane`. No pose may need more: MuJoCo's C collision of 500 random poses
    (pressed into the floor, any pitch, joints anywhere in range) stays within it."""
    import mujoco

    for name in ("hopper", "walker2d"):
        m = make_locomotion(name).mj_model
        data, rng, most = mujoco.MjData(m), np.random.default_rng(0), 0
        for _ in range(500):
            qpos = m.qpos0.copy()
            qpos[1], qpos[2] = rng.uniform(-0.6, 1.0), rng.uniform(-np.pi, np.pi)   # root height, pitch
            for joint in range(3, m.njnt):
                qpos[m.jnt_qposadr[joint]] = rng.uniform(*m.jnt_range[joint])
            data.qpos[:] = qpos
            mujoco.mj_forward(m, data)
            most = max(most, data.ncon)
        assert 0 < most <= contact_slots_per_lane(m), (name, most)


def test_short_line_search_keeps_the_trajectories():
    """The default 8 line-search steps give the XML's 50-step physics bit for bit on the parity
    rollout (60 steps of random actions): the search has converged long before. A lane's result
    does not depend on the batch it is vmapped in, so one lane shows what a batch computes (the
    solver settings reaching the model are checked above)."""
    xml, default = make_locomotion("hopper", solver=MjxSolverConfig(ls_iterations=None)), make_env("hopper")
    assert xml.mj_model.opt.ls_iterations == 50 and default.mj_model.opt.ls_iterations == 8
    inputs = [jnp.asarray(x, jnp.float32) for x in _parity_inputs(default)]
    short = jax.device_get(_parity_rollout("hopper")(*inputs))
    full = jax.device_get(_rollout_fn(xml)(*inputs))
    jax.tree_util.tree_map(np.testing.assert_array_equal, short, full)
