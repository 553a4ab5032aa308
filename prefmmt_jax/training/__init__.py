"""Reward training: Bradley-Terry loss, the jitted training loop, checkpoints, loaded reward models.

- `losses`: `segment_score`, `bt_loss`, `bt_accuracy`;
- `config`: static `RewardTrainConfig`, traced `RewardHparams`, per-model defaults, PT's schedule;
- `state`: `RewardTrainState`, `init_state`, the optimizer with traced hyper-parameters;
- `trainer`: `train_epoch` / `train_epochs` (`lax.scan`), `evaluate`, `fit`, `fit_many_seeds`;
- `checkpoint`: orbax arrays + JSON configs (`save_checkpoint`, `load_checkpoint`, `latest_checkpoint`);
- `reward_model`: `RewardModel`, `load_reward_model` (no pickle).
"""
from prefmmt_jax.training.checkpoint import (latest_checkpoint, load_checkpoint, save_checkpoint,
                                             save_reward_model)
from prefmmt_jax.training.config import (MODEL_NAMES, RewardHparams, RewardTrainConfig, canonical_model_name,
                                         default_hparams, default_train_config, lr_multiplier)
from prefmmt_jax.training.losses import bt_accuracy, bt_loss, segment_score
from prefmmt_jax.training.reward_model import RewardModel, load_reward_model
from prefmmt_jax.training.trainer import (FitResult, RewardTrainState, evaluate, evaluate_params_many,
                                          fit, fit_many_seeds,
                                          init_many, init_state, prepare_pairs, train_epoch, train_epochs,
                                          train_step)

__all__ = ["FitResult", "MODEL_NAMES", "RewardHparams", "RewardModel", "RewardTrainConfig", "RewardTrainState",
           "bt_accuracy", "bt_loss", "canonical_model_name", "default_hparams", "default_train_config",
           "evaluate", "evaluate_params_many", "fit", "fit_many_seeds", "init_many", "init_state", "latest_checkpoint",
           "load_checkpoint", "load_reward_model", "lr_multiplier", "prepare_pairs", "save_checkpoint",
           "save_reward_model", "segment_score", "train_epoch", "train_epochs", "train_step"]
