"""Reward-training configuration: static `RewardTrainConfig` + traced `RewardHparams`.

Static fields (shapes, counts, kinds) are hashable and reach `jit` through the state's treedef;
traced fields (learning rate, weight decay, schedule shape) are arrays in `RewardHparams`, so a
learning-rate / weight-decay sweep is a `vmap` over stacked hparams.

Per-model defaults follow PT / PrefMMT (`pt_contract.md` §6.1-6.2, `prefmmt_model.md` §3, §5):
- PT, PrefMMT, PrefIntra, PrefInter: AdamW (wd 1e-4), lr 1e-4, PT's warmup-cosine schedule
  (lr -> 10*lr over the first 10% of steps, cosine back to lr at the end);
- MR: Adam 3e-4, constant; PrefLSTM (PT's NMR): Adam 1e-3, constant.
"""
from __future__ import annotations

import dataclasses
import math
from typing import Any

import flax.struct
import jax.numpy as jnp

from prefmmt_jax.errors import PrefMMTInputError
from prefmmt_jax.finite import check_hparam

MODEL_NAMES = ("MR", "PrefLSTM", "PT", "PrefMMT", "PrefIntra", "PrefInter")
# PT's CLI names for the same models.
MODEL_ALIASES = {"PrefTransformer": "PT", "NMR": "PrefLSTM"}
OPTIMIZERS = ("adamw", "adam")
SCHEDULES = ("warmup_cosine", "constant")
DROPOUT_PRNGS = ("threefry", "rbg")


def canonical_model_name(name: str) -> str:
    """Map PT's names (PrefTransformer, NMR) to ours; reject unknown names with the list."""
    name = MODEL_ALIASES.get(name, name)
    if name not in MODEL_NAMES:
        raise PrefMMTInputError(f"unknown model type {name!r}", field="model_type",
                                expected=f"one of {MODEL_NAMES + tuple(MODEL_ALIASES)}")
    return name


@dataclasses.dataclass(frozen=True)
class RewardTrainConfig:
    """Static training settings (hashable; changing one recompiles)."""
    batch_size: int = 256        # pairs per minibatch (PT README)
    n_epochs: int = 10000        # PT / PrefMMT README
    query_len: int = 100         # segment length T
    num_query: int = 100         # training pairs per epoch; drives PT's schedule arithmetic
    eval_every: int = 5          # epochs between held-out evaluations (PT eval_period)
    ckpt_every: int = 0          # epochs between resume checkpoints in fit(); 0 = off
    optimizer: str = "adamw"
    schedule: str = "warmup_cosine"
    early_stop: bool = False     # PT: off by default; min_delta 1e-3, patience 10 (evaluations)
    min_delta: float = 1e-3
    patience: int = 10
    # Generator of the dropout masks. "threefry" is JAX's default (and PT's); "rbg" draws them with
    # XLA's RngBitGenerator from a key derived from the same threefry key: other masks, equally
    # deterministic, meant to be cheaper on GPU (its GPU timing is still to be measured: BENCHMARKS.md).
    dropout_prng: str = "threefry"

    def __post_init__(self):
        for name in ("batch_size", "n_epochs", "query_len", "num_query", "eval_every"):
            value = getattr(self, name)
            if not isinstance(value, int) or value < 1:
                raise PrefMMTInputError(f"{name} must be a positive int, got {value!r}", field=name,
                                        expected="an int >= 1")
        if self.ckpt_every < 0:
            raise PrefMMTInputError(f"ckpt_every must be >= 0, got {self.ckpt_every}", field="ckpt_every",
                                    expected="an int >= 0")
        check_hparam("min_delta", self.min_delta, allow_equal=True)
        if not isinstance(self.patience, int) or self.patience < 1:
            raise PrefMMTInputError(f"patience must be a positive int, got {self.patience!r}", field="patience",
                                    expected="an int >= 1")
        for name, allowed in (("optimizer", OPTIMIZERS), ("schedule", SCHEDULES),
                              ("dropout_prng", DROPOUT_PRNGS)):
            if getattr(self, name) not in allowed:
                raise PrefMMTInputError(f"unknown {name} {getattr(self, name)!r}", field=name,
                                        expected=f"one of {allowed}")

    # --- PT's schedule arithmetic (new_preference_reward_main.py) -------------------------------
    @property
    def steps_per_epoch(self) -> int:
        """Minibatches we run per epoch: ceil(N / B) (the last one partial, padded with weight 0).

        PT counts `int(N / B) + 1`; the two agree unless N is a multiple of B, where PT's extra
        minibatch is empty. We skip that empty step (it would be a mean over zero pairs).
        """
        return max(1, math.ceil(self.num_query / self.batch_size))

    @property
    def effective_batch_size(self) -> int:
        """PT slices `perm[i*B : min((i+1)*B, N)]`: with N < B the single batch has N pairs."""
        return min(self.batch_size, self.num_query)

    @property
    def pt_interval(self) -> int:
        return int(self.num_query / self.batch_size) + 1

    @property
    def total_steps(self) -> int:
        """PT: total_steps = n_epochs * interval (the schedule's horizon)."""
        return self.n_epochs * self.pt_interval

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> "RewardTrainConfig":
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = set(data) - known
        if unknown:
            raise PrefMMTInputError(f"unknown train-config fields {sorted(unknown)}", field="train_config",
                                    expected=f"fields among {sorted(known)}")
        return cls(**data)

    def replace(self, **changes) -> "RewardTrainConfig":
        return dataclasses.replace(self, **changes)


@flax.struct.dataclass
class RewardHparams:
    """Traced hyper-parameters (scalars, or stacked along a leading sweep axis)."""
    lr: Any = 1e-4
    weight_decay: Any = 1e-4
    warmup_fraction: Any = 0.1   # PT: warmup_steps = int(0.1 * total_steps)
    peak_factor: Any = 10.0      # PT: peak lr = 10 * lr

    def as_arrays(self) -> "RewardHparams":
        return RewardHparams(*(jnp.asarray(v, jnp.float32) for v in
                               (self.lr, self.weight_decay, self.warmup_fraction, self.peak_factor)))

    def to_dict(self) -> dict[str, Any]:
        def plain(value):
            arr = jnp.asarray(value)
            return float(arr) if arr.ndim == 0 else [float(v) for v in arr.reshape(-1)]
        return {"lr": plain(self.lr), "weight_decay": plain(self.weight_decay),
                "warmup_fraction": plain(self.warmup_fraction), "peak_factor": plain(self.peak_factor)}

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> "RewardHparams":
        return cls(**{k: data[k] for k in ("lr", "weight_decay", "warmup_fraction", "peak_factor") if k in data})


def check_reward_hparams(hparams: RewardHparams) -> RewardHparams:
    """Reject a NaN / inf / non-positive learning rate and out-of-range schedule settings (each entry
    of a sweep array too) before anything is trained; traced values pass through."""
    check_hparam("lr", hparams.lr)
    check_hparam("weight_decay", hparams.weight_decay, allow_equal=True)
    check_hparam("warmup_fraction", hparams.warmup_fraction, allow_equal=True, maximum=1.0)
    check_hparam("peak_factor", hparams.peak_factor)
    return hparams


_DEFAULTS = {
    # name: (optimizer, schedule, lr, weight_decay)
    "PT": ("adamw", "warmup_cosine", 1e-4, 1e-4),
    "PrefMMT": ("adamw", "warmup_cosine", 1e-4, 1e-4),
    "PrefIntra": ("adamw", "warmup_cosine", 1e-4, 1e-4),
    "PrefInter": ("adamw", "warmup_cosine", 1e-4, 1e-4),
    "MR": ("adam", "constant", 3e-4, 0.0),
    "PrefLSTM": ("adam", "constant", 1e-3, 0.0),
}


def default_hparams(model_name: str, **overrides) -> RewardHparams:
    optimizer, schedule, lr, wd = _DEFAULTS[canonical_model_name(model_name)]
    values = {"lr": lr, "weight_decay": wd, "warmup_fraction": 0.1,
              "peak_factor": 10.0 if schedule == "warmup_cosine" else 1.0}
    values.update(overrides)
    return check_reward_hparams(RewardHparams(**values))


def default_train_config(model_name: str, **overrides) -> RewardTrainConfig:
    optimizer, schedule, _, _ = _DEFAULTS[canonical_model_name(model_name)]
    values = {"optimizer": optimizer, "schedule": schedule}
    values.update(overrides)
    return RewardTrainConfig(**values)


def lr_multiplier(step, train_cfg: RewardTrainConfig, hparams: RewardHparams):
    """Learning-rate factor at optimizer step `step` (0 = first update), traced in hparams.

    warmup_cosine reproduces `optax.warmup_cosine_decay_schedule(init=lr, peak=peak*lr,
    warmup_steps=W, decay_steps=total, end=lr)` divided by lr, as PT builds it:
    W = floor(warmup_fraction * total), linear lr -> peak*lr over W steps, then cosine from
    peak*lr down to lr at step `total`, constant after.
    """
    if train_cfg.schedule == "constant":
        return jnp.ones((), jnp.float32)
    step = jnp.asarray(step, jnp.float32)
    total = jnp.float32(train_cfg.total_steps)
    peak = jnp.asarray(hparams.peak_factor, jnp.float32)
    warmup = jnp.floor(jnp.asarray(hparams.warmup_fraction, jnp.float32) * total)
    warm_value = 1.0 + (peak - 1.0) * jnp.clip(step / jnp.maximum(warmup, 1.0), 0.0, 1.0)
    decay_len = jnp.maximum(total - warmup, 1.0)
    progress = jnp.clip(step - warmup, 0.0, decay_len) / decay_len
    alpha = 1.0 / peak  # end value / peak value
    cosine = 0.5 * (1.0 + jnp.cos(jnp.pi * progress))
    decay_value = peak * ((1.0 - alpha) * cosine + alpha)
    return jnp.where(step < warmup, warm_value, decay_value)
