"""A tiny hand-built hopper dataset with simulator state, for the labelling tests."""
from __future__ import annotations

import numpy as np


def hopper_dataset(n_episodes: int = 4, episode_len: int = 24, seed: int = 0) -> dict:
    """D4RL-format rows from random actions in gymnasium's hopper.xml (MuJoCo on the CPU, frame skip 4).

    Episode e's actions are scaled by (e + 1) / n_episodes, so later episodes move more. Every
    episode ends in a timeout; rewards are the forward velocity (what the scripted teacher reads)."""
    import mujoco

    from prefmmt_jax.envs.locomotion import CONFIGS, gymnasium_asset

    model = mujoco.MjModel.from_xml_path(gymnasium_asset(CONFIGS["hopper"].xml_file))
    data = mujoco.MjData(model)
    rng = np.random.default_rng(seed)
    rows = {k: [] for k in ("observations", "actions", "rewards", "qpos", "qvel", "next_observations")}
    obs_of = lambda d: np.concatenate([d.qpos[1:], np.clip(d.qvel, -10, 10)])
    for episode in range(n_episodes):
        mujoco.mj_resetData(model, data)
        data.qpos[:] = model.qpos0 + rng.uniform(-5e-3, 5e-3, model.nq)
        data.qpos[1] = 1.25
        mujoco.mj_forward(model, data)
        for _ in range(episode_len):
            action = rng.uniform(-1, 1, model.nu) * (episode + 1) / n_episodes
            rows["observations"].append(obs_of(data))
            rows["qpos"].append(data.qpos.copy())
            rows["qvel"].append(data.qvel.copy())
            x0 = data.qpos[0]
            data.ctrl[:] = action
            for _ in range(4):
                mujoco.mj_step(model, data)
            rows["actions"].append(action)
            rows["rewards"].append((data.qpos[0] - x0) / (4 * model.opt.timestep))
            rows["next_observations"].append(obs_of(data))
    n = n_episodes * episode_len
    timeouts = np.zeros(n, bool)
    timeouts[episode_len - 1::episode_len] = True
    return {"observations": np.asarray(rows["observations"], np.float32),
            "next_observations": np.asarray(rows["next_observations"], np.float32),
            "actions": np.asarray(rows["actions"], np.float32), "rewards": np.asarray(rows["rewards"], np.float32),
            "terminals": np.zeros(n, bool), "timeouts": timeouts,
            "infos/qpos": np.asarray(rows["qpos"], np.float32), "infos/qvel": np.asarray(rows["qvel"], np.float32)}
