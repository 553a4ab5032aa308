"""Reward-model configs: frozen, hashable dataclasses (static under `jit`), a registry and presets.

Every config has `name` (which model), `score_reduction` (how training reduces `aux["score_terms"]`
to a segment score) and `dtype` (compute dtype; parameters are always float32).
`to_dict()` gives a JSON-serialisable dict; `config_from_dict(d)` rebuilds an equal config.
"""
from __future__ import annotations

import dataclasses
from typing import Any, ClassVar, Mapping

import jax.numpy as jnp

from prefmmt_jax.errors import PrefMMTInputError

MODEL_NAMES = ("MR", "PrefLSTM", "PT", "PrefMMT", "PrefIntra", "PrefInter")
PRESETS = ("paper", "tiny")
SCORE_REDUCTIONS = ("sum", "mean", "last")
DTYPES = ("float32", "bfloat16")


def _require(condition: bool, field: str, expected: str, value: Any) -> None:
    if not condition:
        raise PrefMMTInputError(f"bad reward-model config value {value!r}", field=field, expected=expected)


def _positive_int(value: Any) -> bool:
    return isinstance(value, int) and not isinstance(value, bool) and value > 0


def _rate(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool) and 0.0 <= value < 1.0


@dataclasses.dataclass(frozen=True)
class RewardModelConfig:
    """Fields shared by every reward model."""

    name: str
    score_reduction: str
    dtype: str = "float32"

    _NAMES: ClassVar[tuple] = ()  # filled per subclass: which registry names this class serves

    def __post_init__(self):
        # Lists (from JSON or user overrides) become tuples so the config stays hashable.
        for field in dataclasses.fields(self):
            value = getattr(self, field.name)
            if isinstance(value, list):
                object.__setattr__(self, field.name, tuple(value))
        _require(self.name in self._NAMES, "name", f"one of {self._NAMES} for {type(self).__name__}",
                 self.name)
        _require(self.score_reduction in SCORE_REDUCTIONS, "score_reduction", f"one of {SCORE_REDUCTIONS}",
                 self.score_reduction)
        _require(self.dtype in DTYPES, "dtype", f"one of {DTYPES}", self.dtype)
        self._validate()

    def _validate(self) -> None:  # per-model checks
        pass

    @property
    def compute_dtype(self):
        return jnp.bfloat16 if self.dtype == "bfloat16" else jnp.float32

    def to_dict(self) -> dict:
        out = {}
        for field in dataclasses.fields(self):
            if field.name.startswith("_"):
                continue
            value = getattr(self, field.name)
            out[field.name] = list(value) if isinstance(value, tuple) else value
        return out


def _dims(value: Any) -> bool:
    return isinstance(value, tuple) and len(value) > 0 and all(_positive_int(v) for v in value)


@dataclasses.dataclass(frozen=True)
class MRConfig(RewardModelConfig):
    """Markovian reward: MLP on concat(s, a) (PT `JaxPref/MR.py`). The paper defines the score as a sum;
    PT's code uses the mean, which is our default."""

    name: str = "MR"
    score_reduction: str = "mean"
    hidden_dims: tuple = (256, 256)
    final_init_scale: float = 1e-2  # variance_scaling(1e-2, fan_in, uniform) on the last layer (PT)

    _NAMES: ClassVar[tuple] = ("MR",)

    def _validate(self):
        _require(_dims(self.hidden_dims), "hidden_dims", "a non-empty tuple of positive ints", self.hidden_dims)
        _require(isinstance(self.final_init_scale, (int, float)) and self.final_init_scale > 0,
                 "final_init_scale", "a positive float", self.final_init_scale)


@dataclasses.dataclass(frozen=True)
class LSTMConfig(RewardModelConfig):
    """PrefLSTM as PT's NMR: MLP -> LSTM -> concat(x, h_t) -> MLP -> Dense(1); score = sum."""

    name: str = "PrefLSTM"
    score_reduction: str = "sum"
    embed_dims: tuple = (256, 128, 128)
    lstm_hidden: int = 128
    head_dims: tuple = (128, 64, 64)
    dropout: float = 0.1

    _NAMES: ClassVar[tuple] = ("PrefLSTM",)

    def _validate(self):
        _require(_dims(self.embed_dims), "embed_dims", "a non-empty tuple of positive ints", self.embed_dims)
        _require(_dims(self.head_dims), "head_dims", "a non-empty tuple of positive ints", self.head_dims)
        _require(_positive_int(self.lstm_hidden), "lstm_hidden", "a positive int", self.lstm_hidden)
        _require(_rate(self.dropout), "dropout", "a rate in [0, 1)", self.dropout)


@dataclasses.dataclass(frozen=True)
class _TransformerFields(RewardModelConfig):
    embed_dim: int = 256
    n_head: int = 4
    mlp_ratio: int = 4
    embd_dropout: float = 0.1
    attn_dropout: float = 0.1
    resid_dropout: float = 0.1
    layer_norm_eps: float = 1e-5
    max_timestep: int = 1000  # timestep table has max_timestep + 1 rows; row 0 = padding
    head_hidden: int = 128

    def _validate(self):
        _require(_positive_int(self.embed_dim), "embed_dim", "a positive int", self.embed_dim)
        _require(_positive_int(self.n_head) and self.embed_dim % self.n_head == 0, "n_head",
                 f"a positive int dividing embed_dim={self.embed_dim}", self.n_head)
        _require(_positive_int(self.mlp_ratio), "mlp_ratio", "a positive int", self.mlp_ratio)
        for field in ("embd_dropout", "attn_dropout", "resid_dropout"):
            _require(_rate(getattr(self, field)), field, "a rate in [0, 1)", getattr(self, field))
        _require(isinstance(self.layer_norm_eps, float) and self.layer_norm_eps > 0, "layer_norm_eps",
                 "a positive float", self.layer_norm_eps)
        _require(_positive_int(self.max_timestep), "max_timestep", "a positive int", self.max_timestep)
        _require(_positive_int(self.head_hidden), "head_hidden", "a positive int", self.head_hidden)


@dataclasses.dataclass(frozen=True)
class PTConfig(_TransformerFields):
    """Preference Transformer (pt_contract.md §9). Defaults: README n_layer 1 / n_head 4 / embd 256,
    and `use_weighted_sum=True` (the paper's preference attention; PT's README leaves it False)."""

    name: str = "PT"
    score_reduction: str = "mean"
    n_layer: int = 1
    use_weighted_sum: bool = True
    pref_attn_embd_dim: int = 256

    _NAMES: ClassVar[tuple] = ("PT",)

    def _validate(self):
        super()._validate()
        _require(_positive_int(self.n_layer), "n_layer", "a positive int", self.n_layer)
        _require(isinstance(self.use_weighted_sum, bool), "use_weighted_sum", "a bool", self.use_weighted_sum)
        _require(_positive_int(self.pref_attn_embd_dim), "pref_attn_embd_dim", "a positive int",
                 self.pref_attn_embd_dim)


# Which encoders each multimodal name has: (intra-modal encoders, inter-modal joint encoder).
_MMT_PARTS = {"PrefMMT": (True, True), "PrefIntra": (True, False), "PrefInter": (False, True)}


@dataclasses.dataclass(frozen=True)
class MMTConfig(_TransformerFields):
    """PrefMMT and its ablations. `n_intra_layer == 0` means no intra-modal encoders (PrefInter);
    `n_inter_layer == 0` means no inter-modal joint encoder (PrefIntra). The name fixes which are zero."""

    name: str = "PrefMMT"
    score_reduction: str = "sum"
    n_intra_layer: int = 3
    n_inter_layer: int = 3

    _NAMES: ClassVar[tuple] = tuple(_MMT_PARTS)

    def _validate(self):
        super()._validate()
        has_intra, has_inter = _MMT_PARTS[self.name]
        if has_intra:
            _require(_positive_int(self.n_intra_layer), "n_intra_layer", f"a positive int for {self.name}",
                     self.n_intra_layer)
        else:
            _require(self.n_intra_layer == 0, "n_intra_layer", f"0 for {self.name} (no intra-modal encoders)",
                     self.n_intra_layer)
        if has_inter:
            _require(_positive_int(self.n_inter_layer), "n_inter_layer", f"a positive int for {self.name}",
                     self.n_inter_layer)
        else:
            _require(self.n_inter_layer == 0, "n_inter_layer",
                     f"0 for {self.name} (no inter-modal joint encoder)", self.n_inter_layer)

    @property
    def use_intra_encoder(self) -> bool:
        return self.n_intra_layer > 0

    @property
    def use_inter_encoder(self) -> bool:
        return self.n_inter_layer > 0


CONFIG_CLASSES = {"MR": MRConfig, "PrefLSTM": LSTMConfig, "PT": PTConfig,
                  "PrefMMT": MMTConfig, "PrefIntra": MMTConfig, "PrefInter": MMTConfig}

_TINY_TRANSFORMER = dict(embed_dim=32, n_head=2, head_hidden=16)
_PRESET_FIELDS = {
    "paper": {
        "MR": {}, "PrefLSTM": {}, "PT": {}, "PrefMMT": {},
        "PrefIntra": {"n_inter_layer": 0}, "PrefInter": {"n_intra_layer": 0},
    },
    "tiny": {
        "MR": {"hidden_dims": (32, 32)},
        "PrefLSTM": {"embed_dims": (32, 16, 16), "lstm_hidden": 16, "head_dims": (16, 8, 8)},
        "PT": {**_TINY_TRANSFORMER, "n_layer": 1, "pref_attn_embd_dim": 32},
        "PrefMMT": {**_TINY_TRANSFORMER, "n_intra_layer": 1, "n_inter_layer": 1},
        "PrefIntra": {**_TINY_TRANSFORMER, "n_intra_layer": 1, "n_inter_layer": 0},
        "PrefInter": {**_TINY_TRANSFORMER, "n_intra_layer": 0, "n_inter_layer": 1},
    },
}


def _check_name(name: Any) -> type:
    if name not in CONFIG_CLASSES:
        raise PrefMMTInputError(f"unknown reward model {name!r}", field="name",
                                expected=f"one of {', '.join(MODEL_NAMES)}")
    return CONFIG_CLASSES[name]


def _public_fields(cls) -> tuple:
    return tuple(f.name for f in dataclasses.fields(cls) if not f.name.startswith("_"))


def _check_keys(cls, keys, where: str) -> None:
    valid = _public_fields(cls)
    unknown = sorted(set(keys) - set(valid))
    if unknown:
        raise PrefMMTInputError(f"unknown {where} field(s) {unknown} for {cls.__name__}",
                                field=unknown[0], expected=f"one of {', '.join(valid)}")


def get_config(name: str, preset: str = "paper", **overrides) -> RewardModelConfig:
    """The config of model `name` for `preset` ("paper" = published defaults, "tiny" = CPU tests),
    with `overrides` applied. Unknown names, presets and fields raise `PrefMMTInputError`."""
    cls = _check_name(name)
    if preset not in PRESETS:
        raise PrefMMTInputError(f"unknown preset {preset!r}", field="preset", expected=f"one of {PRESETS}")
    _check_keys(cls, overrides, "override")
    fields = {**_PRESET_FIELDS[preset][name], **overrides}
    return cls(name=name, **fields)


def config_from_dict(d: Mapping[str, Any]) -> RewardModelConfig:
    """Inverse of `config.to_dict()` (e.g. after a JSON round trip)."""
    if not isinstance(d, Mapping) or "name" not in d:
        raise PrefMMTInputError("a reward-model config dict needs a 'name'", field="name",
                                expected=f"one of {', '.join(MODEL_NAMES)}")
    cls = _check_name(d["name"])
    _check_keys(cls, d, "config")
    return cls(**dict(d))
