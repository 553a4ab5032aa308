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

from typing import Callable, Dict, Tuple

import numpy as np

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


# The tasks whose data expert is not MetaWorld's scripted policy: (recipe entry, batched policy). A
# task absent here adds nothing to its recipe hash, so its datasets keep their hashes.
_OWN_EXPERTS: Dict[str, Tuple[str, Callable[[np.ndarray], np.ndarray]]] = {
    "button-press": ("centred_button_press_v1", centred_button_press)}


def _own_expert(task: str):
    from prefmmt_jax.envs.metaworld import canonical_metaworld_task

    return _OWN_EXPERTS.get(canonical_metaworld_task(task))


def data_expert(task: str) -> Callable[[np.ndarray], np.ndarray]:
    """The expert of ``task``'s own noise levels (batched)."""
    from prefmmt_jax.envs.metaworld import scripted_policy

    own = _own_expert(task)
    return own[1] if own else scripted_policy(task)


def policy_in(env_task: str, policy_task: str) -> Callable[[np.ndarray], np.ndarray]:
    """What runs ``policy_task``'s episodes in ``env_task``'s data: the env's own data expert, or
    (cross-task) MetaWorld's scripted policy of the other task."""
    from prefmmt_jax.envs.metaworld import scripted_policy

    return data_expert(env_task) if policy_task == env_task else scripted_policy(policy_task)


def expert_recipe(task: str) -> Dict[str, str]:
    """What the data expert adds to ``task``'s recipe hash: nothing for MetaWorld's own."""
    own = _own_expert(task)
    return {"expert": own[0]} if own else {}


def expert_description(task: str) -> str:
    own = _own_expert(task)
    return own[0].replace("_", " ") if own else "metaworld scripted expert"
