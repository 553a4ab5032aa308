"""PT's checkpoint layout: `model.pkl` / `best_model.pkl` = pickle of
{'reward_model': PTRewardWrapper, 'variant': dict, 'epoch': int} (`pt_contract.md` §3).

PT's loader (`train_offline.py: initialize_model`) opens `best_model.pkl` if it exists, else
`model.pkl`, with stdlib `pickle.load`, and calls `ckpt['reward_model'].get_reward(batch)`.
We write with stdlib pickle (protocol 4; PT writes with cloudpickle, which stdlib loads the same),
atomically. Reading a pickle runs code, so `load_pt_checkpoint` refuses unless `trust_pickle=True`.
"""
from __future__ import annotations

import os
import pickle
from typing import Any

from prefmmt_jax.compat.pt_wrapper import PTRewardWrapper
from prefmmt_jax.data.atomic import atomic_write_bytes
from prefmmt_jax.errors import PrefMMTInputError

MODEL_PKL = "model.pkl"
BEST_MODEL_PKL = "best_model.pkl"


def _payload(wrapper: PTRewardWrapper, variant: dict | None, epoch: int) -> bytes:
    return pickle.dumps({"reward_model": wrapper, "variant": dict(variant or {}), "epoch": int(epoch)},
                        protocol=4)


def export_pt_checkpoint(run_dir: str, state, *, best_params: Any = None, variant: dict | None = None,
                         epoch: int | None = None, best_epoch: int | None = None) -> dict[str, str]:
    """Write `model.pkl` (the final state) and `best_model.pkl` (best params, when given) into `run_dir`."""
    os.makedirs(run_dir, exist_ok=True)
    epoch = int(state.epoch) if epoch is None else int(epoch)
    paths = {"model": os.path.join(run_dir, MODEL_PKL)}
    atomic_write_bytes(paths["model"], _payload(PTRewardWrapper(state), variant, epoch))
    if best_params is not None:
        paths["best_model"] = os.path.join(run_dir, BEST_MODEL_PKL)
        best = PTRewardWrapper(state.replace(params=best_params))
        atomic_write_bytes(paths["best_model"], _payload(best, variant, epoch if best_epoch is None else best_epoch))
    return paths


def load_pt_checkpoint(run_dir: str, trust_pickle: bool = False) -> dict:
    """PT's loader: `best_model.pkl` if present, else `model.pkl`, via stdlib pickle (needs trust)."""
    candidates = [os.path.join(run_dir, BEST_MODEL_PKL), os.path.join(run_dir, MODEL_PKL)]
    path = next((p for p in candidates if os.path.isfile(p)), None)
    if path is None:
        raise PrefMMTInputError("no PT checkpoint found", file=run_dir, field=MODEL_PKL,
                                expected=f"{BEST_MODEL_PKL} or {MODEL_PKL} in the run directory")
    if not trust_pickle:
        raise PrefMMTInputError("refusing to unpickle: loading a pickle can run arbitrary code; pass "
                                "trust_pickle=True (CLI --trust_pickle) only for files you trust",
                                file=path, field="trust_pickle", expected="trust_pickle=True")
    with open(path, "rb") as handle:
        ckpt = pickle.load(handle)
    if not isinstance(ckpt, dict) or "reward_model" not in ckpt:
        raise PrefMMTInputError("not a PT reward checkpoint", file=path, field="reward_model",
                                expected="a dict with 'reward_model', 'variant', 'epoch'")
    return ckpt
