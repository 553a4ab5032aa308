"""The paper preset's locomotion data: rebuilt from committed behaviour policies, identically."""
import json
import os

import jax
import numpy as np
import pytest

from prefmmt_jax.data.content_hash import array_digest
from prefmmt_jax.data.d4rl import load_d4rl_hdf5
from prefmmt_jax.errors import PrefMMTInputError
from prefmmt_jax.generate import api, behaviour, locomotion
from prefmmt_jax.generate.presets import get_preset
from prefmmt_jax.rl.networks import TanhGaussianPolicy
from test_generate import ACT_DIM, ENV_FACTORY, OBS_DIM

PRESET = get_preset("test-rebuild")
INTERVAL = 800            # SAC transitions between checkpoints in the bundle (2 blocks of 4 x 100)


def _bundle(folder, scale=1.0):
    hidden = PRESET.locomotion.sac.hidden_dims
    actor = TanhGaussianPolicy(hidden_dims=hidden, action_dim=ACT_DIM)
    actors = {i: jax.tree_util.tree_map(lambda x: x * scale, actor.init_params(jax.random.PRNGKey(i), OBS_DIM))
              for i in (0, 1, 3)}
    meta = {"obs_dim": OBS_DIM, "act_dim": ACT_DIM, "hidden_dims": list(hidden), "medium_index": 1,
            "expert_index": 3, "expert_rule": "best", "sac_config": {},
            "checkpoints": [{"index": i, "env_steps": (i + 1) * 200, "transitions": (i + 1) * INTERVAL,
                             "updates": 0, "eval_return": float(10 * i), "train_seconds": None}
                            for i in range(4)]}
    return behaviour.write_bundle("hopper", actors, meta, folder)


def _build(cache, bundles):
    return api.build("test-rebuild", ["hopper-medium-replay", "hopper-medium-expert"], cache, progress=False,
                     env_factory=ENV_FACTORY, bundle_folder=bundles)


def _digest(results):
    out = {}
    for task in ("hopper-medium-replay", "hopper-medium-expert"):
        raw = load_d4rl_hdf5(results[task]["hdf5"])
        out[task] = array_digest({k: v for k, v in raw.items() if k != "attrs"})
        out[task + "/labels"] = array_digest(dict(np.load(results[task]["labels"]["synthetic"]["npz"])))
    return out


@pytest.fixture(scope="module")
def rebuilt(tmp_path_factory):
    bundles = tmp_path_factory.mktemp("bundles")
    _bundle(bundles)
    first = _build(tmp_path_factory.mktemp("a"), bundles)
    second = _build(tmp_path_factory.mktemp("b"), bundles)
    return {"bundles": bundles, "first": first, "second": second}


def test_two_rebuilds_give_the_same_arrays_and_labels(rebuilt):
    assert _digest(rebuilt["first"]) == _digest(rebuilt["second"])


def test_medium_replay_is_random_then_each_checkpoint_in_turn(rebuilt):
    raw = load_d4rl_hdf5(rebuilt["first"]["hopper-medium-replay"]["hdf5"])
    # medium = checkpoint 1: a random block, then checkpoint 0's block, INTERVAL rows each
    assert raw["rewards"].shape[0] == 2 * INTERVAL
    uniform_logp = -ACT_DIM * np.log(2.0)
    logp = raw["infos/action_log_probs"]
    np.testing.assert_allclose(logp[:INTERVAL], uniform_logp, rtol=1e-6)
    assert not np.allclose(logp[INTERVAL:], uniform_logp)
    assert raw["attrs"]["medium_checkpoint"] == 1 and raw["attrs"]["expert_checkpoint"] == 3
    # lanes are whole: every lane's last row ends an episode (terminal or timeout)
    lane_ends = np.arange(1, 2 * INTERVAL // 100 + 1) * 100 - 1
    assert np.all(raw["terminals"][lane_ends] | raw["timeouts"][lane_ends])


def test_expert_data_come_from_the_expert_actor(rebuilt):
    root = rebuilt["first"]["hopper-medium-expert"]["root"]
    expert = load_d4rl_hdf5(locomotion.dataset_path(root, "hopper", "expert"))
    medium = load_d4rl_hdf5(locomotion.dataset_path(root, "hopper", "medium"))
    assert expert["attrs"]["checkpoint"] == 3 and medium["attrs"]["checkpoint"] == 1
    bundle = behaviour.load_bundle("hopper", rebuilt["bundles"])
    actor = TanhGaussianPolicy(hidden_dims=PRESET.locomotion.sac.hidden_dims, action_dim=ACT_DIM)
    obs, act = expert["observations"][:50], expert["actions"][:50]
    lp_expert = np.asarray(actor.log_prob(bundle.actors[3], obs, act))
    np.testing.assert_allclose(lp_expert, expert["infos/action_log_probs"][:50], rtol=1e-4, atol=1e-4)
    lp_medium = np.asarray(actor.log_prob(bundle.actors[1], obs, act))
    assert not np.allclose(lp_medium, expert["infos/action_log_probs"][:50], atol=1e-2)


def test_another_bundle_rebuilds_other_data(rebuilt, tmp_path):
    _bundle(tmp_path / "bundles", scale=0.5)
    other = _build(tmp_path / "cache", tmp_path / "bundles")
    a, b = _digest(rebuilt["first"]), _digest(other)
    assert a["hopper-medium-replay"] != b["hopper-medium-replay"]


def test_bundle_of_other_shapes_is_refused(tmp_path):
    npz, meta_path = _bundle(tmp_path)
    meta = json.loads(open(meta_path).read())
    meta["hidden_dims"] = [7, 7]
    with open(meta_path, "w") as f:
        json.dump(meta, f)
    with pytest.raises(PrefMMTInputError, match="do not match the actor"):
        behaviour.load_bundle("hopper", tmp_path)
    with pytest.raises(PrefMMTInputError, match="bundle not found"):
        behaviour.load_bundle("walker2d", tmp_path)


def test_bundles_live_per_preset_inside_the_package_data(capsys):
    """A rebuilding preset reads ``behaviour_policies/<preset>/``, the folder setup.cfg ships; the
    CLI trains bundles only for rebuilding presets."""
    import configparser
    import fnmatch
    import pathlib

    root = pathlib.Path(__file__).resolve().parents[1]
    cfg = configparser.ConfigParser()
    cfg.read(root / "setup.cfg")
    globs = [g.strip() for g in cfg["options.package_data"]["prefmmt_jax.generate"].split(",")]
    package = root / "prefmmt_jax" / "generate"
    for name in ("paper", "tiny", "test-rebuild"):
        npz, meta = behaviour.bundle_paths("hopper", behaviour.preset_bundle_folder(name))
        for path in (npz, meta):
            rel = path.relative_to(package).as_posix()
            assert rel.startswith(f"behaviour_policies/{name}/")
            assert any(fnmatch.fnmatch(rel, g) for g in globs), rel
    assert behaviour.main(["train", "--task", "hopper", "--root", "unused", "--preset", "full"]) == 2
    err = capsys.readouterr().err
    assert "paper" in err and len(err.strip().splitlines()) == 1


def test_grouped_rollout_runs_each_groups_policy_in_its_own_lanes():
    """Lanes [g * L, (g + 1) * L) act with group g's actor and mode: a swapped axis mixes them."""
    from prefmmt_jax.rl import sac
    env = ENV_FACTORY("hopper", 40) if ENV_FACTORY is not None else None
    if env is None:
        pytest.skip("needs the toy env")
    hidden = PRESET.locomotion.sac.hidden_dims
    actor = TanhGaussianPolicy(hidden_dims=hidden, action_dim=ACT_DIM)
    a0, a1, a2 = (actor.init_params(jax.random.PRNGKey(i), OBS_DIM) for i in range(3))
    params = jax.tree_util.tree_map(lambda *x: np.stack(x), a0, a1, a2)
    modes = np.array([sac.MODE_UNIFORM, sac.MODE_DETERMINISTIC, sac.MODE_SAMPLE], np.int32)
    reset, rollout = sac.make_rollout_fn(env, hidden, 6, 5, groups=3)
    _, traj = rollout(params, reset(jax.random.PRNGKey(7)), modes)
    obs, act, logp = (np.asarray(traj[k]) for k in ("observations", "actions", "log_probs"))   # [T, 6, ...]
    np.testing.assert_allclose(logp[:, :2], -ACT_DIM * np.log(2.0), rtol=1e-6)
    det = np.asarray(actor.deterministic(a1, obs[:, 2:4].reshape(-1, OBS_DIM))).reshape(act[:, 2:4].shape)
    np.testing.assert_allclose(act[:, 2:4], det, rtol=1e-5, atol=1e-6)
    lp2 = np.asarray(actor.log_prob(a2, obs[:, 4:].reshape(-1, OBS_DIM), act[:, 4:].reshape(-1, ACT_DIM)))
    np.testing.assert_allclose(lp2.reshape(logp[:, 4:].shape), logp[:, 4:], rtol=1e-4, atol=1e-4)
    assert not np.allclose(act[:, 4:], np.asarray(actor.deterministic(a2, obs[:, 4:].reshape(-1, OBS_DIM))).reshape(act[:, 4:].shape))
    with pytest.raises(PrefMMTInputError, match="do not divide"):
        sac.make_rollout_fn(env, hidden, 6, 5, groups=4)


def test_a_task_builds_only_the_datasets_it_reads(rebuilt, tmp_path):
    """hopper-medium-replay rebuilds medium-replay + references; medium-expert later adds medium,
    expert and their stitch, leaving medium-replay as it was (and as an all-at-once build makes it)."""
    from prefmmt_jax.generate.manifest import Manifest
    first = api.build("test-rebuild", ["hopper-medium-replay"], tmp_path, progress=False,
                      env_factory=ENV_FACTORY, bundle_folder=rebuilt["bundles"])
    assert sorted(first) == ["hopper-medium-replay"]
    root = first["hopper-medium-replay"]["root"]
    pieces = Manifest(root).pieces
    assert {"hopper/medium-replay", "hopper/references", "labels/hopper-medium-replay-v2"} <= set(pieces)
    for kind in ("medium", "expert", "medium-expert"):
        assert f"hopper/{kind}" not in pieces
        assert not os.path.exists(locomotion.dataset_path(root, "hopper", kind))
    stamp = pieces["hopper/medium-replay"]["finished"]
    later = api.build("test-rebuild", ["hopper-medium-expert"], tmp_path, progress=False,
                      env_factory=ENV_FACTORY, bundle_folder=rebuilt["bundles"])
    pieces = Manifest(root).pieces
    assert {"hopper/medium", "hopper/expert", "hopper/medium-expert"} <= set(pieces)
    assert pieces["hopper/medium-replay"]["finished"] == stamp
    both = _digest(rebuilt["first"])
    assert _digest(first | later) == both


def test_committed_bundles_are_their_presets_sac_runs():
    """Every committed bundle loads (actor shapes), records its preset's SAC settings, and its medium /
    expert picks follow the preset's rule on the bundle's own evaluations."""
    from prefmmt_jax.generate import presets
    from prefmmt_jax.generate.locomotion import choose_expert, choose_medium, medium_level_return
    from prefmmt_jax.rl.sac import CheckpointRecord

    found = []
    for name in ("paper", "tiny"):
        folder = behaviour.preset_bundle_folder(name)
        loco = presets.get_preset(name).locomotion
        for task in ("hopper", "walker2d"):
            if not behaviour.bundle_paths(task, folder)[0].is_file():
                continue
            bundle = behaviour.load_bundle(task, folder)
            sac_config = {**loco.sac.to_dict(), "episode_length": loco.sac.episode_length or loco.episode_length}
            assert bundle.meta["sac_config"] == json.loads(json.dumps(sac_config)), (name, task)
            records = [CheckpointRecord(**{**r, "eval_returns": [], "path": None}) for r in bundle.meta["checkpoints"]]
            expert = choose_expert(records, loco.expert_checkpoint)
            assert bundle.expert_index == expert.index
            assert bundle.meta.get("medium_rule", "fraction") == loco.medium_rule, (name, task)
            level = medium_level_return(task, loco)
            assert bundle.meta.get("medium_level_return") == level
            medium = choose_medium(records, loco.medium_fraction, expert, loco.medium_rule, level)
            refined = bundle.meta.get("medium_refinement")
            if refined is None:
                assert bundle.medium_index == medium.index
            else:                                # picked again among candidates on longer evaluations
                assert refined["first_pick"] == medium.index
                means = {int(i): m for i, m in refined["sampled_means"].items()}
                near = sorted((r for r in records if r.index < expert.index),
                              key=lambda r: (abs(r.sampled_return - level), r.index))[:len(means)]
                assert sorted(means) == sorted(r.index for r in near) == refined["candidates"]
                assert bundle.medium_index == min(means, key=lambda i: (abs(means[i] - level), i))
            assert set(bundle.actors) == set(range(bundle.medium_index + 1)) | {bundle.expert_index}
            if loco.dense_checkpoints_until:         # a checkpoint every chunk up to the medium one
                steps = [c["transitions"] for c in bundle.meta["checkpoints"][:bundle.medium_index + 1]]
                per_chunk = loco.sac.steps_per_chunk * loco.sac.n_envs
                assert steps == [per_chunk * (i + 1) for i in range(len(steps))]
            found.append((name, task))
    assert {("tiny", "hopper"), ("tiny", "walker2d"), ("paper", "hopper"), ("paper", "walker2d")} <= set(found)


@pytest.mark.parametrize("task", ["hopper", "walker2d"])
def test_paper_medium_policy_sits_at_d4rls_medium_level(task):
    """The committed paper bundle's medium checkpoint acts (sampled actions) within 5 normalised
    points of D4RL's medium level, on its short evaluation and, where the pick was refined, on
    its 100 episodes; its expert is better than medium."""
    from prefmmt_jax.generate import d4rl_reference
    bundle = behaviour.load_bundle(task, behaviour.preset_bundle_folder("paper"))
    ck = {c["index"]: c for c in bundle.meta["checkpoints"]}
    level = d4rl_reference.medium_level(task)
    medium = d4rl_reference.normalise(task, ck[bundle.medium_index]["sampled_return"])
    assert abs(medium - level) < 5.0
    refined = bundle.meta.get("medium_refinement")
    if refined is not None:
        long_run = d4rl_reference.normalise(task, refined["sampled_means"][str(bundle.medium_index)])
        assert abs(long_run - level) < 5.0
    assert ck[bundle.expert_index]["eval_return"] > 1.5 * ck[bundle.medium_index]["eval_return"]


def test_a_bundle_of_another_medium_rule_is_refused(tmp_path):
    """A bundle whose medium was picked by the other rule cannot feed a preset: its datasets would
    not be the ones the preset describes."""
    import dataclasses
    from prefmmt_jax.generate import presets
    _bundle(tmp_path)
    preset = presets.get_preset("test-rebuild")
    strict = dataclasses.replace(preset.locomotion, medium_rule="d4rl_level")
    with pytest.raises(PrefMMTInputError, match="medium policy was picked by rule 'fraction'") as err:
        behaviour.rebuild_task("hopper", strict, "test-rebuild", str(tmp_path / "root"), None, 0,
                               bundle_folder=tmp_path)
    assert err.value.field == "medium_rule"


def test_medium_refinement_of_a_sac_run_is_written_and_exported(tmp_path):
    """`refine_medium_pick` on a SAC run folder: each candidate's long evaluation is the mean of
    sampled-action episodes of its own actor, the run's checkpoints.json then names the refined
    medium checkpoint, and the exported bundle carries it and the refinement."""
    import dataclasses
    import flax
    from prefmmt_jax.rl import sac
    from prefmmt_jax.rl.networks import DoubleCritic
    loco = dataclasses.replace(PRESET.locomotion, medium_rule="d4rl_level")
    env = ENV_FACTORY("hopper", loco.episode_length) if ENV_FACTORY else locomotion._env("hopper", loco)
    hidden = loco.sac.hidden_dims
    actor, critic = TanhGaussianPolicy(hidden_dims=hidden, action_dim=ACT_DIM), DoubleCritic(hidden_dims=hidden)
    root = tmp_path / "run"
    ckdir = locomotion.sac_dir(str(root), "hopper")
    os.makedirs(ckdir)
    checkpoints = []
    for i in range(4):
        key = jax.random.PRNGKey(i)
        arrays = {"actor_params": jax.tree_util.tree_map(lambda x: x * (1 + i), actor.init_params(key, OBS_DIM)),
                  "critic_params": critic.init_params(key, OBS_DIM, ACT_DIM),
                  "target_critic_params": critic.init_params(key, OBS_DIM, ACT_DIM),
                  "log_alpha": np.zeros((), np.float32)}
        path = os.path.join(ckdir, f"agent_{i}.msgpack")
        with open(path, "wb") as handle:
            handle.write(flax.serialization.to_bytes(jax.device_get(arrays)))
        checkpoints.append({"index": i, "env_steps": 100 * (i + 1), "transitions": 400 * (i + 1), "updates": i,
                            "eval_return": float(i), "eval_returns": [float(i)], "train_seconds": 1.0,
                            "sampled_return": [5.0, 6.0, 4.0, 9.0][i], "path": os.path.relpath(path, root)})
    summary = {"task": "hopper", "checkpoints": checkpoints, "medium_index": 1, "expert_index": 3,
               "expert_rule": "best", "medium_rule": "d4rl_level", "medium_level_return": 6.0,
               "sac_config": dataclasses.replace(loco.sac, episode_length=loco.episode_length).to_dict()}
    with open(os.path.join(ckdir, "checkpoints.json"), "w") as handle:
        json.dump(summary, handle)

    refined = behaviour.refine_medium_pick("hopper", str(root), env, loco, 0, candidates=2, episodes=4)
    assert refined["candidates"] == [0, 1] and refined["episodes"] == 4 and refined["first_pick"] == 1
    cfg = dataclasses.replace(loco.sac, episode_length=loco.episode_length)
    evaluate = sac.make_evaluator(env, cfg, 4, jax.random.fold_in(locomotion.task_keys("hopper", 0)[0], 11),
                                  mode=sac.MODE_SAMPLE)
    for i in (0, 1):
        own = sac.load_actor_params(os.path.join(root, checkpoints[i]["path"]), OBS_DIM, ACT_DIM, hidden)
        assert refined["sampled_means"][str(i)] == pytest.approx(float(np.mean(evaluate(own))), rel=1e-6)
    means = refined["sampled_means"]
    assert means["0"] != means["1"]                 # the candidates' own actors, not one of them twice
    assert refined["medium_index"] == min((0, 1), key=lambda i: (abs(means[str(i)] - 6.0), i))
    with open(os.path.join(ckdir, "checkpoints.json")) as handle:
        assert json.load(handle)["medium_index"] == refined["medium_index"]
    behaviour.export_bundle("hopper", str(root), tmp_path / "bundles", OBS_DIM, ACT_DIM)
    bundle = behaviour.load_bundle("hopper", tmp_path / "bundles")
    assert bundle.medium_index == refined["medium_index"] and bundle.meta["medium_refinement"] == refined
    assert set(bundle.actors) == set(range(refined["medium_index"] + 1)) | {3}
