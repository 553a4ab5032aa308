"""Drop-in compatibility with Preference Transformer pipelines: PT's wrapper interface and its
`model.pkl` / `best_model.pkl` checkpoint layout (written with plain data only, loaded behind a trust flag)."""
from prefmmt_jax.compat.export import BEST_MODEL_PKL, MODEL_PKL, export_pt_checkpoint, load_pt_checkpoint
from prefmmt_jax.compat.pt_wrapper import PTRewardWrapper

__all__ = ["BEST_MODEL_PKL", "MODEL_PKL", "PTRewardWrapper", "export_pt_checkpoint", "load_pt_checkpoint"]
