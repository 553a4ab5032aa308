"""`PTRewardWrapper`: our reward models behind Preference Transformer's wrapper interface.

PT's pipeline (`pt_contract.md` §2-§4) drives a plain Python object with
- `train(batch)` -> {"cse_loss", "trans_loss"} (one update on a PT pair batch),
- `evaluation(batch)` -> {"eval_cse_loss", "eval_trans_loss"} (train=False),
- `get_reward(batch)` on relabel windows {observations [b,L,O], actions [b,L,A], timestep [b,L] (0 = pad),
  attn_mask [b,L]} -> (rewards [b,L], aux); rewards[:, -1] is the newest transition.
  PT's MR path passes flat [N,O] / [N,A] arrays and expects a flat [N] array (not a tuple): a 2-D
  `observations` gets exactly that.
- properties `model_keys` (("trans",)), `train_states`, `train_params`, `total_steps`.

Pickling (PT saves the wrapper inside `model.pkl` and loads it with stdlib `pickle.load`):
`__getstate__` keeps only plain data -- the model / train configs and hparams as dicts, the dims, and
every array of the train state as (dtype, shape, bytes) -- so the pickle references no jitted function,
no flax module and not even numpy's array reconstructor (it loads under numpy 1.x and 2.x).
`__setstate__` rebuilds the state from a template and the jitted functions on first use. Loading needs
`prefmmt_jax` importable, as PT's loader needs `JaxPref` importable.
"""
from __future__ import annotations


import jax
import jax.numpy as jnp
import numpy as np

from prefmmt_jax.errors import PrefMMTInputError
from prefmmt_jax.training import model_api
from prefmmt_jax.training.config import RewardHparams, RewardTrainConfig
from prefmmt_jax.training.reward_model import RewardModel
from prefmmt_jax.training.trainer import (RewardTrainState, as_raw_key, evaluate_params, init_state,
                                          init_state_jit, prepare_pairs, train_step)

PICKLE_FORMAT = "prefmmt_jax.pt_wrapper/1"


def _leaf_to_plain(leaf) -> tuple:
    arr = np.array(jax.device_get(leaf), order="C", copy=True)  # (ascontiguousarray would make 0-d arrays 1-d)
    return (arr.dtype.str, tuple(int(d) for d in arr.shape), arr.tobytes())


def _plain_to_leaf(item, spec, where: str):
    dtype, shape, payload = item
    arr = np.frombuffer(payload, dtype=np.dtype(dtype)).reshape(shape)
    if tuple(arr.shape) != tuple(spec.shape) or arr.dtype != np.dtype(spec.dtype):
        raise PrefMMTInputError(f"pickled array {where} has shape {arr.shape} {arr.dtype}", field=where,
                                expected=f"{tuple(spec.shape)} {np.dtype(spec.dtype)}")
    return jnp.asarray(arr)


class PTRewardWrapper:
    """PT's reward-model wrapper around a `RewardTrainState` (params + optimizer state + key)."""

    model_keys = ("trans",)

    def __init__(self, state: RewardTrainState, *, with_attention: bool = False):
        self._state = state
        self.with_attention = with_attention

    @classmethod
    def create(cls, model_cfg, train_cfg: RewardTrainConfig, hparams: RewardHparams, obs_dim: int,
               act_dim: int, seed: int = 0) -> "PTRewardWrapper":
        """A freshly initialised wrapper (PT's constructor initialises params too)."""
        return cls(init_state_jit(model_cfg, train_cfg, hparams, obs_dim, act_dim, as_raw_key(seed)))

    # -- PT's properties -----------------------------------------------------------------------
    @property
    def state(self) -> RewardTrainState:
        return self._state

    @property
    def config(self) -> dict:
        return {"model": model_api.model_config_to_dict(self._state.model_cfg),
                "train": self._state.train_cfg.to_dict(), "total_steps": self.total_steps}

    @property
    def observation_dim(self) -> int:
        return self._state.obs_dim

    @property
    def action_dim(self) -> int:
        return self._state.act_dim

    @property
    def train_params(self) -> dict:
        return {"trans": self._state.params}

    @property
    def train_states(self) -> dict:
        from flax.training import train_state
        from prefmmt_jax.training.trainer import make_optimizer
        module = model_api.build_module(self._state.model_cfg, self._state.obs_dim, self._state.act_dim)
        return {"trans": train_state.TrainState(step=self._state.step, apply_fn=module.apply,
                                                params=self._state.params,
                                                tx=make_optimizer(self._state.train_cfg),
                                                opt_state=self._state.opt_state)}

    @property
    def total_steps(self) -> int:
        return self._state.train_cfg.total_steps

    def reward_model(self) -> RewardModel:
        return RewardModel(config=self._state.model_cfg, params=self._state.params,
                           obs_dim=self._state.obs_dim, act_dim=self._state.act_dim)

    # -- PT's methods --------------------------------------------------------------------------
    def train(self, batch: dict) -> dict:
        pairs = prepare_pairs(batch, source="train batch")
        self._state, metrics = train_step(self._state, pairs)
        return {"cse_loss": metrics["loss"], "trans_loss": metrics["loss"]}

    def evaluation(self, batch: dict) -> dict:
        pairs = prepare_pairs(batch, source="evaluation batch")
        metrics = evaluate_params(self._state.params, self._state, pairs)
        return {"eval_cse_loss": metrics["loss"], "eval_trans_loss": metrics["loss"]}

    def get_reward(self, batch: dict):
        if "observations" not in batch or "actions" not in batch:
            raise PrefMMTInputError("get_reward needs 'observations' and 'actions'", field="observations",
                                    expected="PT's relabel batch keys observations, actions, timestep, attn_mask")
        observations = np.asarray(batch["observations"])
        model = self.reward_model()
        if observations.ndim == 2:  # PT's MR path: flat transitions in, flat rewards out
            flat = model.rewards(observations[:, None], np.asarray(batch["actions"])[:, None],
                                 np.ones((observations.shape[0], 1), np.int32), np.ones((observations.shape[0], 1)))
            return flat[:, 0]
        timesteps = batch.get("timestep")
        mask = batch.get("attn_mask")
        if self.with_attention:
            return model.rewards_and_aux(observations, batch["actions"], timesteps, mask)
        return model.rewards(observations, batch["actions"], timesteps, mask), None

    # -- pickling: plain data only ---------------------------------------------------------------
    def __getstate__(self) -> dict:
        state = self._state
        hparams = jax.device_get((state.hparams.lr, state.hparams.weight_decay, state.hparams.warmup_fraction,
                                  state.hparams.peak_factor))
        return {"format": PICKLE_FORMAT,
                "model_config": model_api.model_config_to_dict(state.model_cfg),
                "train_config": state.train_cfg.to_dict(),
                "hparams": RewardHparams(*hparams).to_dict(),
                "obs_dim": int(state.obs_dim), "act_dim": int(state.act_dim),
                "leaves": [_leaf_to_plain(leaf) for leaf in jax.tree_util.tree_leaves(state)],
                "with_attention": bool(self.with_attention)}

    def __setstate__(self, data: dict) -> None:
        if not isinstance(data, dict) or data.get("format") != PICKLE_FORMAT:
            raise PrefMMTInputError(f"unknown pickled wrapper format {data.get('format') if isinstance(data, dict) else type(data)}",
                                    field="format", expected=PICKLE_FORMAT)
        model_cfg = model_api.model_config_from_dict(data["model_config"])
        train_cfg = RewardTrainConfig.from_dict(data["train_config"])
        hparams = RewardHparams.from_dict(data["hparams"])
        obs_dim, act_dim = int(data["obs_dim"]), int(data["act_dim"])
        template = jax.eval_shape(lambda: init_state(model_cfg, train_cfg, hparams, obs_dim, act_dim, 0))
        specs, treedef = jax.tree_util.tree_flatten(template)
        if len(specs) != len(data["leaves"]):
            raise PrefMMTInputError(f"{len(data['leaves'])} pickled arrays, the model needs {len(specs)}",
                                    field="leaves", expected=str(len(specs)))
        leaves = [_plain_to_leaf(item, spec, f"leaves[{i}]")
                  for i, (item, spec) in enumerate(zip(data["leaves"], specs))]
        self._state = jax.tree_util.tree_unflatten(treedef, leaves)
        self.with_attention = bool(data.get("with_attention", False))
