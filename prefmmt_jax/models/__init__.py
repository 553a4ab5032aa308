"""Reward models learned from preferences: PrefMMT (paper), its ablations, and the baselines.

Registry: `get_config(name, preset="paper"|"tiny", **overrides)` -> frozen, hashable config;
`MODEL_NAMES = ("MR", "PrefLSTM", "PT", "PrefMMT", "PrefIntra", "PrefInter")`;
`build_model(config, obs_dim, act_dim)` -> flax.linen module; `config.to_dict()` (JSON-ready, holds the
name) and `config_from_dict(d)` round-trip exactly; `count_params(variables)`; `init_variables(model, key)`.

One call signature for every model:

    rewards, aux = module.apply(variables, observations[B,T,O], actions[B,T,A], timesteps[B,T] int32,
                                mask[B,T] float, train=bool, rngs={"dropout": key})

- timesteps: 0 = padding, 1..T valid, relative to the segment/window (clipped to [0, max_timestep]).
- mask: 1 valid, 0 padding. Padded keys are hidden in every attention; observation/action rows at
  padded steps are zeroed (so garbage in pad rows cannot leak); left-padded windows (relabelling)
  give at the valid steps exactly the rewards of the unpadded window (MR, PrefLSTM included: the LSTM
  holds its carry at padded steps).
- rewards [B,T] float32: r̂_t, 0 at padded steps. Sequence models are causal: rewards[:, t] depends
  only on steps <= t. Relabelling reads rewards[:, -1].
- aux["score_terms"] [B,T]: what training reduces to a segment score,
      score = segment_score(aux["score_terms"], mask, config.score_reduction)
  It equals `rewards` for every model except PT with `use_weighted_sum=True`, where it is the
  preference-attention output z = softmax(q kᵀ) v (not causal; also in aux["weighted_sum"]) while
  `rewards` is v. score_reduction: PrefMMT/PrefIntra/PrefInter "sum" (paper), PT "mean" (PT code),
  MR "mean" (PT code; the paper defines a sum), PrefLSTM "sum".
- aux["attention"]: dict of attention weights, float32, per stream stacked over layers
  [L,B,H,Tq,Tk] ({} for MR/PrefLSTM). PrefMMT: "intra_state", "intra_action", "inter_state"
  (state queries over action keys), "inter_action"; PT: "gpt" (over the 2T interleaved tokens) and
  aux["preference_attention"] [B,T,T] when use_weighted_sum.
- config.dtype "bfloat16" computes in bfloat16 with float32 parameters (softmax always float32).
"""
from prefmmt_jax.models.config import (DTYPES, MODEL_NAMES, PRESETS, SCORE_REDUCTIONS, LSTMConfig, MMTConfig,
                                       MRConfig, PTConfig, RewardModelConfig, config_from_dict, get_config)
from prefmmt_jax.models.registry import build_model, count_params, dummy_inputs, init_variables

__all__ = ["DTYPES", "MODEL_NAMES", "PRESETS", "SCORE_REDUCTIONS", "LSTMConfig", "MMTConfig", "MRConfig",
           "PTConfig", "RewardModelConfig", "build_model", "config_from_dict", "count_params", "dummy_inputs",
           "get_config", "init_variables"]
