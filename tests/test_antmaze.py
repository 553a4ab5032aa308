"""AntMaze MJX env (walls, goal success) and the D4RL-format datasets + labels it produces.

MJX compiles slowly on CPU: the env's physics is compiled once for the module (one jitted rollout
function serves every physics test) and the dataset test uses the ``test`` preset (Euler
integrator, random actions, 2 lanes x 1000 steps)."""
import json
import os

import h5py
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from prefmmt_jax.envs.antmaze import OBS_SIZE, build_mj_model, eval_goal_centre, make_antmaze
from prefmmt_jax.envs.maze import make_maze
from prefmmt_jax.errors import PrefMMTInputError

N_STEPS = 20


@pytest.fixture(scope="module")
def medium():
    env = make_antmaze("medium")

    @jax.jit
    def run(xy, goal, force_xy, key):
        qpos = env.init_qpos.at[:2].set(xy)
        state = env.reset_to(qpos, jnp.zeros(env.nv), goal, key)
        force = jnp.zeros_like(state.pipeline_state.xfrc_applied).at[1, :2].set(force_xy)  # body 1: torso
        state = state.replace(pipeline_state=state.pipeline_state.replace(xfrc_applied=force))

        def body(s, _):
            s = env.step(s, jnp.zeros(env.action_size))
            return s, (s.reward, s.done, s.pipeline_state.qpos[:2], s.obs)

        _, out = jax.lax.scan(body, state, None, length=N_STEPS)
        return out

    return env, run


def test_env_shapes_and_reset(medium):
    env, _ = medium
    assert env.observation_size == OBS_SIZE == 29 and env.action_size == 8
    assert env.episode_length == 1000 and abs(env.dt - 0.1) < 1e-9
    s = jax.jit(env.reset)(jax.random.PRNGKey(3))
    assert s.obs.shape == (29,)
    np.testing.assert_allclose(np.asarray(s.obs[:15]), np.asarray(s.pipeline_state.qpos[:15]))
    assert np.all(np.abs(np.asarray(s.obs[:2])) <= 0.1)              # eval start: origin + U(-0.1, 0.1)
    goal = np.asarray(s.info["goal"])
    assert np.all(goal >= 20.0) and np.all(goal <= 21.5)             # (20, 20) + U(0, 1.5)^2


def test_goal_success_detection(medium):
    env, run = medium
    key = jax.random.PRNGKey(0)
    goal = jnp.asarray([20.5, 20.5])
    rewards, dones, xys, _ = run(goal, goal, jnp.zeros(2), key)       # start on the goal
    assert float(rewards[0]) == 1.0 and float(dones[0]) == 1.0
    far_rewards, far_dones, _, _ = run(jnp.asarray([0.0, 0.0]), goal, jnp.zeros(2), key)
    assert float(far_rewards.max()) == 0.0 and float(far_dones.max()) == 0.0
    # the reward is exactly the 0.5 m test on the final xy
    dist = np.linalg.norm(np.asarray(xys) - np.asarray(goal), axis=1)
    np.testing.assert_array_equal(np.asarray(rewards) == 1.0, dist <= 0.5)


def test_wall_stops_the_ant(medium):
    env, run = medium
    mass = float(env.mj_model.body_subtreemass[1])
    # Cell (1, 2) is free (centre x = 4), cell (1, 3) is a wall: its face is at x = 6.
    _, _, xys, obs = run(jnp.asarray([4.0, 0.0]), jnp.asarray([20.5, 20.5]), jnp.asarray([4.0 * mass * 9.81, 0.0]),
                         jax.random.PRNGKey(1))
    x = np.asarray(xys)[:, 0]
    assert np.all(np.isfinite(np.asarray(obs)))
    assert x.max() > 5.0, "the push should have driven the ant up to the wall"
    assert x.max() < 6.0 - 0.25 + 0.1, f"torso crossed the wall face: max x {x.max():.3f}"


def test_model_contacts_are_restricted():
    from mujoco.mjx._src import collision_driver as cd

    maze = make_maze("BIG_MAZE_TEST")
    merged = build_mj_model(maze, "merged", "restricted")
    naive = build_mj_model(maze, "naive", "all")
    n_ant_geoms = 13
    pairs = list(cd.geom_pairs(merged))
    assert len(pairs) == n_ant_geoms * (1 + len(maze.merged_wall_boxes()))   # ant x (floor + walls)
    assert len(list(cd.geom_pairs(naive))) > 2 * len(pairs)
    ant_ids = set(range(merged.ngeom)) - {merged.geom("floor").id} - {
        i for i in range(merged.ngeom) if merged.geom(i).name.startswith("wall_")}
    assert len(ant_ids) == n_ant_geoms
    for g1, g2, _ in pairs:
        assert (g1 in ant_ids) != (g2 in ant_ids), "only ant-vs-world pairs"


def test_broad_phase_keeps_every_wall_contact():
    """walls="cells" culls pairs with MJX's broad phase; it must find the same active contacts
    (distance below the margin) as the same boxes checked pair by pair, for ant poses pressed
    against walls and corners."""
    from mujoco import mjx

    from prefmmt_jax.envs.antmaze import exact_broad_phase_pairs

    culled, full = make_antmaze("medium", walls="cells"), make_antmaze("medium", walls="naive", contacts="restricted")
    assert exact_broad_phase_pairs(culled.mj_model, 4.0) == 4 * 12           # 12 capsules, <= 4 boxes each
    maze = culled.maze
    rng = np.random.default_rng(0)
    n = 256
    cells = [maze.free_cells[i] for i in rng.integers(0, len(maze.free_cells), n)]
    # torso near a corner of its free cell, so legs reach into up to three neighbouring cells
    offsets = rng.choice([-1.0, 1.0], (n, 2)) * rng.uniform(1.0, 1.9, (n, 2))
    qpos = np.tile(np.asarray(culled.init_qpos), (n, 1))
    qpos[:, :2] = [np.asarray(maze.cell_to_xy(*c)) + o for c, o in zip(cells, offsets)]
    qpos[:, 2] = rng.uniform(0.2, 0.8, n)
    qpos[:, 3:7] = rng.normal(size=(n, 4))
    qpos[:, 3:7] /= np.linalg.norm(qpos[:, 3:7], axis=1, keepdims=True)
    qpos[:, 7:] = rng.uniform(-0.6, 0.6, (n, 8))

    def contacts(env):
        def one(q):
            d = mjx.make_data(env.sys).replace(qpos=q)
            c = mjx.collision(env.sys, mjx.kinematics(env.sys, d))._impl.contact
            return c.dist, c.geom
        return jax.jit(jax.vmap(one))(jnp.asarray(qpos, jnp.float32))

    (dist_c, geom_c), (dist_f, geom_f) = contacts(culled), contacts(full)
    assert dist_c.shape[1] < dist_f.shape[1] / 2                              # the narrow phase shrank
    margin = float(culled.mj_model.geom_margin.max())                      # contacts are active below it
    n_wall_hits = 0
    for i in range(n):
        hits_c = sorted((tuple(g), round(float(d), 4)) for d, g in zip(np.asarray(dist_c[i]), np.asarray(geom_c[i]))
                        if d < margin)
        hits_f = sorted((tuple(g), round(float(d), 4)) for d, g in zip(np.asarray(dist_f[i]), np.asarray(geom_f[i]))
                        if d < margin)
        assert hits_c == hits_f, f"pose {i}: culled {hits_c} vs every pair {hits_f}"
        n_wall_hits += sum(culled.mj_model.geom(int(g[1])).name.startswith("wall_") for g, _ in hits_f)
    assert n_wall_hits >= n, "the poses must press into walls for the check to mean anything"


def test_broad_phase_refuses_boxes_too_large_for_its_bound():
    from prefmmt_jax.envs.maze import Maze

    small = Maze(make_maze("BIG_MAZE_TEST").grid, scaling=1.0)   # 1 m cells: reach 0.75 + 0.36 + 0.01 > 1
    with pytest.raises(PrefMMTInputError, match="broad phase"):
        build_mj_model(small, "cells", "restricted")
    with pytest.raises(PrefMMTInputError, match="ant-only contacts"):
        make_antmaze("medium", walls="cells", contacts="all")


def test_eval_goal_centres_and_bad_options():
    assert eval_goal_centre("medium") == (20.0, 20.0)
    assert eval_goal_centre("large") == (32.0, 24.0)
    with pytest.raises(PrefMMTInputError, match="walls"):
        make_antmaze("medium", walls="bricks")
    with pytest.raises(PrefMMTInputError, match="unknown AntMaze options"):
        make_antmaze("medium", colour="red")


def test_dataset_files_validate(tmp_path):
    from prefmmt_jax.data.d4rl import load_d4rl_hdf5
    from prefmmt_jax.data.labels import load_labels
    from prefmmt_jax.generate.antmaze import ensure_antmaze_data, get_preset

    preset = get_preset("test")
    out = ensure_antmaze_data("antmaze-medium-diverse", "test", str(tmp_path), seed=0, progress=False)
    assert not out["skipped"]
    data = load_d4rl_hdf5(out["hdf5"])
    n_episodes = preset.n_lanes * preset.episodes_per_lane
    n = n_episodes * preset.episode_length
    assert n_episodes >= 2
    assert data["observations"].shape == (n, 29) and data["actions"].shape == (n, 8)
    assert data["infos/goal"].shape == (n, 2)
    assert data["infos/qpos"].shape == (n, 15) and data["infos/qvel"].shape == (n, 14)
    assert np.all(np.abs(data["actions"]) <= 1.0)
    timeouts = np.asarray(data["timeouts"], bool)
    np.testing.assert_array_equal(np.flatnonzero(timeouts), np.arange(1, n_episodes + 1) * 1000 - 1)
    # one commanded goal per episode; obs are qpos[:15] + qvel[:14] of the same row
    goals = data["infos/goal"].reshape(n_episodes, 1000, 2)
    assert np.all(goals == goals[:, :1])
    assert not np.allclose(goals[0, 0], goals[1, 0])               # a new goal at each reset
    np.testing.assert_allclose(data["observations"][:, :15], data["infos/qpos"], atol=1e-6)
    np.testing.assert_allclose(data["observations"][:, 15:], data["infos/qvel"], atol=1e-6)
    # within an episode, next_observations[t] == observations[t + 1]
    within = ~timeouts[:-1]
    np.testing.assert_allclose(data["next_observations"][:-1][within], data["observations"][1:][within], atol=1e-6)
    with h5py.File(out["hdf5"], "r") as handle:
        target = np.asarray(json.loads(handle.attrs["eval_target"]))
        assert "NOT A GOAL REACHER" in handle.attrs["low_level_quality"]
    assert np.all(target >= 20.0) and np.all(target <= 21.5)
    dist = np.linalg.norm(data["next_observations"][:, :2] - target, axis=1)
    np.testing.assert_array_equal(data["rewards"] == 1.0, dist <= 0.5)
    np.testing.assert_array_equal(np.asarray(data["terminals"], bool), dist <= 0.5)
    # labels: both teachers, PT's three files + our npz, same pairs
    root = out["labels_root"]
    assert out["labels"]["scripted"]["npz"] == os.path.join(root, "scripted", "antmaze-medium-diverse-v2.npz")
    scripted = load_labels(os.path.join(root, "scripted", "antmaze-medium-diverse-v2.npz"))
    synthetic = load_labels(os.path.join(root, "synthetic", "antmaze-medium-diverse-v2.npz"))
    assert len(scripted.indices_1) == preset.n_pairs
    np.testing.assert_array_equal(scripted.indices_1, synthetic.indices_1)
    assert sorted(os.listdir(os.path.join(root, "scripted", "antmaze-medium-diverse-v2"))) == [
        f"indices_2_num{preset.n_pairs}", f"indices_num{preset.n_pairs}", "label_human"]
    # random actions never reach a target 20 m away: every scripted label is a tie (label_type 1)
    np.testing.assert_array_equal(scripted.labels, np.full((preset.n_pairs, 2), 0.5, np.float32))
    assert synthetic.metadata["markovian"] is False
    # second call: found in the manifest, nothing rebuilt
    assert ensure_antmaze_data("antmaze-medium-diverse", "test", str(tmp_path), seed=0, progress=False)["skipped"]


def test_synthetic_teacher_prefers_progress():
    from prefmmt_jax.generate.antmaze import maze_progress_scores, path_distance

    maze = make_maze("BIG_MAZE_TEST")
    target = np.asarray([20.5, 20.5])
    # path distance: 10 cells from the origin cell, 0 at the target
    d = path_distance(maze, np.asarray([[0.0, 0.0], [20.5, 20.5]]), target)
    assert d[0] == pytest.approx(40.0) and d[1] == pytest.approx(0.0)
    # two clips: one walks from the start along the corridor (cell (1,2) -> (2,2)), one stands still
    xys = np.zeros((10, 2))
    xys[5:] = [4.0, 4.0]
    xys[:5] = [0.0, 0.0]
    rewards = np.zeros(10)
    s = maze_progress_scores(xys, rewards, np.asarray([0, 0]), 10, maze, target)
    assert s[0] == pytest.approx(8.0)                                  # two cells closer
    s_still = maze_progress_scores(np.zeros((10, 2)), rewards, np.asarray([0]), 10, maze, target)
    assert s_still[0] == pytest.approx(0.0)
