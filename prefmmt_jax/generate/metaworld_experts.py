"""The expert each MetaWorld dataset's own noise levels run: MetaWorld's scripted policy, except
where that policy's behaviour is not what the task's reward pays for.

button-press: MetaWorld's scripted press (v2 = v3) aims the hand 7 cm below the button's centre, so
the gripper's centre (the reward's ``tcp_center``) stays about 11 cm from the button, outside the
5 cm within which the reward's press term (+8 x ``button_pressed``) is paid. Its successful
episodes return about 450, less than a hand hovering in front of the button (up to about 1,900),
so IQL with the task reward learns not to press. A policy trained on that reward (SAC, as CPL's and
most offline MetaWorld data are) presses with the gripper's centre and an open gripper, which the
reward's first term (``2 x hamacher(obs[3], near_button)``, obs[3] being the gripper's opening)
also pays. ``centred_button_press`` does that: at the noise levels 0.1-1.0 it succeeds in 94-100 %
of episodes and returns about 3,500-4,250 (the `paper` build; DATASETS.md).

Only a task's own levels use its data expert. Cross-task episodes (another task's policy in this
task's env) keep MetaWorld's scripted policies, so the other tasks' datasets do not change.
"""
from __future__ import annotations

from typing import Callable, Dict

import numpy as np

# Recipe entries of the tasks whose data expert is not MetaWorld's scripted policy. A task absent
# here adds nothing to its recipe hash, so its datasets keep their hashes.
_OWN_EXPERTS: Dict[str, str] = {"button-press": "centred_button_press_v1"}

# Hand offset from the button's centre that puts the gripper's centre on it (the hand body sits
# above the finger pads), and the push past the button's face once aligned.
_PRESS_HAND_OFFSET = np.array([0.0, 0.0, 0.015])
_PRESS_PUSH = 0.02
_ALIGN_TOLERANCE = 0.02
_GAIN = 25.0        # MetaWorld's scripted policies' proportional gain


def _centred_press_action(obs: np.ndarray) -> np.ndarray:
    hand, button = obs[:3], obs[4:7]
    target = button + _PRESS_HAND_OFFSET
    if np.all(np.isclose(hand[[0, 2]], target[[0, 2]], atol=_ALIGN_TOLERANCE)):
        target[1] += _PRESS_PUSH                 # aligned: push the button in (+y)
    else:
        target[1] = hand[1] - 0.1                # align in x and z while backing off, as MetaWorld's does
    action = np.empty(4)
    # MetaWorld's policies.move: a P-controller on the hand's position, clipped by the env.
    action[:3] = _GAIN * (target - hand)
    action[3] = -1.0                             # open gripper
    return action


def centred_button_press(obs: np.ndarray) -> np.ndarray:
    """Batched (obs [n, 39] -> actions [n, 4]) button press with the gripper's centre."""
    return np.stack([_centred_press_action(o) for o in np.asarray(obs, dtype=np.float64)])


def data_expert(task: str) -> Callable[[np.ndarray], np.ndarray]:
    """The expert of ``task``'s own noise levels (batched)."""
    from prefmmt_jax.envs.metaworld import canonical_metaworld_task, scripted_policy

    name = _OWN_EXPERTS.get(canonical_metaworld_task(task))
    if name == "centred_button_press_v1":
        return centred_button_press
    return scripted_policy(task)


def expert_recipe(task: str) -> Dict[str, str]:
    """What the data expert adds to ``task``'s recipe hash: nothing for MetaWorld's own."""
    from prefmmt_jax.envs.metaworld import canonical_metaworld_task

    name = _OWN_EXPERTS.get(canonical_metaworld_task(task))
    return {"expert": name} if name else {}


def expert_description(task: str) -> str:
    from prefmmt_jax.envs.metaworld import canonical_metaworld_task

    name = _OWN_EXPERTS.get(canonical_metaworld_task(task))
    return name.replace("_", " ") if name else "metaworld scripted expert"
