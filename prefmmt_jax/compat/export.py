"""PT's checkpoint layout: `model.pkl` / `best_model.pkl` = pickle of
{'reward_model': PTRewardWrapper, 'variant': dict, 'epoch': int} (`pt_contract.md` §3).

PT's loader (`train_offline.py: initialize_model`) opens `best_model.pkl` if it exists, else
`model.pkl`, with stdlib `pickle.load`, and calls `ckpt['reward_model'].get_reward(batch)`.
We write with stdlib pickle (protocol 4; PT writes with cloudpickle, which stdlib loads the same),
atomically. The pickle holds plain data only: the wrapper's class (its one global), and builtins
(dict, list, tuple, str, bytes, numbers, None) for the configs, the arrays' bytes and the variant.

Reading a pickle runs code, so `load_pt_checkpoint` refuses unless `trust_pickle=True`, and even then
reads through `read_pt_pickle`, a restricted unpickler that admits exactly what the export writes:
the one global `prefmmt_jax.compat.pt_wrapper.PTRewardWrapper` and the layout above. Anything else
(`os.system`, PT's own JaxPref objects, numpy reconstructors) is refused by name.
"""
from __future__ import annotations

import json
import os
import pickle
from typing import Any

from prefmmt_jax.compat.pt_wrapper import PTRewardWrapper
from prefmmt_jax.data.atomic import atomic_write_bytes
from prefmmt_jax.errors import PrefMMTInputError

MODEL_PKL = "model.pkl"
BEST_MODEL_PKL = "best_model.pkl"


PAYLOAD_KEYS = frozenset({"reward_model", "variant", "epoch"})
# (module, name) of every global an export may reference: the wrapper's class and nothing else
_EXPORT_GLOBALS = {("prefmmt_jax.compat.pt_wrapper", "PTRewardWrapper"): PTRewardWrapper}


def _payload(wrapper: PTRewardWrapper, variant: dict | None, epoch: int) -> bytes:
    # the variant goes through JSON, so it holds builtins only and the pickle no other global
    plain_variant = json.loads(json.dumps(dict(variant or {}), sort_keys=True,
                                          default=lambda v: v.item() if hasattr(v, "item") else str(v)))
    return pickle.dumps({"reward_model": wrapper, "variant": plain_variant, "epoch": int(epoch)},
                        protocol=4)


class _ExportUnpickler(pickle.Unpickler):
    """Resolves only the globals in `_EXPORT_GLOBALS`; any other reference is refused by name."""

    def __init__(self, handle, file: str):
        super().__init__(handle)
        self._file = file

    def find_class(self, module: str, name: str):
        target = _EXPORT_GLOBALS.get((module, name))
        if target is None:
            raise PrefMMTInputError(
                f"pickle refers to '{module}.{name}', which a prefmmt_jax export never holds; refusing to "
                "load it even with trust_pickle (PT's own JaxPref checkpoints load in PT)", file=self._file,
                field="pickle", expected="a model.pkl / best_model.pkl written by export_pt_checkpoint")
        return target

    def persistent_load(self, pid):
        raise PrefMMTInputError("pickle uses persistent ids", file=self._file, field="pickle",
                                expected="a model.pkl / best_model.pkl written by export_pt_checkpoint")


def read_pt_pickle(path: str) -> dict:
    """Read one exported `model.pkl` / `best_model.pkl` through the restricted unpickler and check its
    layout ({'reward_model': PTRewardWrapper, 'variant': dict, 'epoch': int}). The caller has
    decided to trust the file; this still admits nothing but what the export writes."""
    try:
        with open(path, "rb") as handle:
            ckpt = _ExportUnpickler(handle, path).load()
    except PrefMMTInputError:
        raise
    except Exception as exc:  # truncated or garbage pickles raise many types
        raise PrefMMTInputError(f"cannot unpickle ({type(exc).__name__}: {str(exc)[:200]})", file=path,
                                field="pickle", expected="a complete model.pkl written by export_pt_checkpoint") from exc
    if not isinstance(ckpt, dict) or set(ckpt) != PAYLOAD_KEYS or not isinstance(ckpt["reward_model"], PTRewardWrapper) \
            or not isinstance(ckpt["variant"], dict) or type(ckpt["epoch"]) is not int:
        raise PrefMMTInputError("not a PT reward checkpoint of prefmmt_jax", file=path, field="reward_model",
                                expected="a dict {'reward_model': PTRewardWrapper, 'variant': dict, 'epoch': int}")
    return ckpt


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
    """PT's loader: `best_model.pkl` if present, else `model.pkl` (needs trust; restricted unpickler)."""
    candidates = [os.path.join(run_dir, BEST_MODEL_PKL), os.path.join(run_dir, MODEL_PKL)]
    path = next((p for p in candidates if os.path.isfile(p)), None)
    if path is None:
        raise PrefMMTInputError("no PT checkpoint found", file=run_dir, field=MODEL_PKL,
                                expected=f"{BEST_MODEL_PKL} or {MODEL_PKL} in the run directory")
    if not trust_pickle:
        raise PrefMMTInputError("refusing to unpickle: loading a pickle can run arbitrary code; pass "
                                "trust_pickle=True (CLI --trust_pickle) only for files you trust",
                                file=path, field="trust_pickle", expected="trust_pickle=True")
    return read_pt_pickle(path)
