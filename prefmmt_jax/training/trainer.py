"""Jitted Bradley-Terry reward training: explicit state, `lax.scan` over minibatches, `vmap` over seeds.

- `init_state(model_cfg, train_cfg, hparams, obs_dim, act_dim, key)` -> `RewardTrainState`.
- `train_epoch(state, pairs)`: one jitted epoch. The state's key is split into a permutation key and
  a dropout key; the pairs are reshuffled and `lax.scan` runs ceil(N/B) minibatches. The last,
  partial minibatch is *padded* with re-used indices of weight 0, so its loss is the mean over its
  real pairs exactly as PT's `perm[i*B : min((i+1)*B, N)]` slice (static shapes, nothing dropped).
- `train_epochs(state, pairs, num_epochs)`: many epochs in one call (`fori_loop` with a traced trip
  count, so every chunk length reuses one compilation). `fit` uses it between evaluations.
- Both segments of a pair see the SAME dropout key (PT): the two segments are stacked on a leading
  axis and the model is `vmap`-ed over it with an unbatched key, so the dropout masks coincide.
- `evaluate(state, pairs)`: deterministic (train=False) loss / accuracy over all pairs.
- `fit(...)`: epochs with a progress bar, held-out evaluation every `eval_every` epochs, best-on-held-
  out params kept (lowest held-out loss, PT's rule; train loss when there is no held-out set),
  optional resume checkpoints.
- `fit_many_seeds(...)`: the same with `init_state`, `train_epochs` and `evaluate` vmapped over seeds
  (and over stacked hparams); by default training, every held-out evaluation and the keep of the
  best params run in one scan on the device (`_train_and_evaluate`), a few calls a fit.
- Pairs that cannot show what training learns (all ties, or no held-out pairs) give one
  `RewardTrainingWarning` at the start of `fit` / `fit_many_seeds`.
- Divergence: NaN / inf / non-positive hyper-parameters are refused before training; a loss or a
  parameter that stops being finite ends `fit` / `fit_many_seeds` with a `DivergenceError` at the
  evaluation or checkpoint boundary where it is seen, before anything of it is saved.
"""
from __future__ import annotations

import dataclasses
import functools
import math
import warnings
from typing import Any, Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np
import optax

from prefmmt_jax.errors import PrefMMTInputError
from prefmmt_jax.finite import DivergenceError, is_finite_number, nonfinite_leaves
from prefmmt_jax.training import model_api
from prefmmt_jax.training.config import RewardHparams, RewardTrainConfig, check_reward_hparams
from prefmmt_jax.training.losses import _TIE_TOLERANCE, bt_accuracy, bt_pair_losses, segment_score
# the state lives in its own module (checkpoint.py imports it too); its names stay reachable here
from prefmmt_jax.training.state import (RewardTrainState, as_raw_key, init_state, learning_rate,
                                        make_optimizer, set_hyperparams)

class RewardTrainingWarning(UserWarning):
    """Reward training runs, but on pairs that cannot show what it learns (all ties, nothing held out)."""


PAIR_KEYS = ("observations", "actions", "observations_2", "actions_2", "timestep_1", "timestep_2", "labels")

# Incremented each time the epoch body is traced (tests use it to prove one compilation).
TRACE_COUNTS = {"train_epoch": 0, "train_epochs": 0, "evaluate": 0}


# ---------------------------------------------------------------------------------------------
# pieces


def prepare_pairs(batch: dict, *, source: str = "pairs") -> dict:
    """Keep PT's pair keys, cast them (float32 / int32) and check that the shapes agree."""
    missing = [k for k in PAIR_KEYS if k not in batch]
    if missing:
        raise PrefMMTInputError(f"missing pair keys {missing}", file=source, field=missing[0],
                                expected=f"keys {PAIR_KEYS}")
    out = {}
    for k in PAIR_KEYS:
        dtype = jnp.int32 if k.startswith("timestep") else jnp.float32
        out[k] = jnp.asarray(batch[k], dtype)
    n, steps = out["observations"].shape[:2]
    checks = {"observations": (n, steps, out["observations"].shape[-1]),
              "observations_2": (n, steps, out["observations"].shape[-1]),
              "actions": (n, steps, out["actions"].shape[-1]),
              "actions_2": (n, steps, out["actions"].shape[-1]),
              "timestep_1": (n, steps), "timestep_2": (n, steps), "labels": (n, 2)}
    for k, shape in checks.items():
        if out[k].shape != shape:
            raise PrefMMTInputError(f"shape {out[k].shape} does not match the other pair arrays",
                                    file=source, field=k, expected=str(shape))
    return out


def num_pairs(pairs: dict) -> int:
    return int(pairs["labels"].shape[0])


def _n_ties(pairs: dict) -> int:
    labels = np.asarray(pairs["labels"], np.float32)
    return int(np.sum(np.abs(labels[:, 0] - labels[:, 1]) < _TIE_TOLERANCE))


def warn_uninformative_pairs(train_pairs: dict, eval_pairs: dict | None) -> None:
    """One warning for pairs whose metrics say nothing: accuracy counts decisive (non-tie) pairs
    only, so all-tie pairs read "accuracy 0" and a missing held-out set has no held-out numbers."""
    problems = []
    n_train = num_pairs(train_pairs)
    if n_train and _n_ties(train_pairs) == n_train:
        problems.append(f"every one of the {n_train} training pairs is a tie ([0.5, 0.5]): the model learns no "
                        "order of segments, and its training accuracy (decisive pairs only) reads 0")
    if eval_pairs is None or num_pairs(eval_pairs) == 0:
        problems.append("there are no held-out pairs: the best model is chosen by the training loss and no "
                        "held-out loss or accuracy is measured (hold some out: a held-out fraction > 0)")
    elif _n_ties(eval_pairs) == num_pairs(eval_pairs):
        problems.append(f"every one of the {num_pairs(eval_pairs)} held-out pairs is a tie: held-out accuracy "
                        "(decisive pairs only) is undefined and reads 0")
    if problems:
        warnings.warn("reward training: " + "; ".join(problems), RewardTrainingWarning, stacklevel=3)


def pair_scores(params, model_cfg, train_cfg: RewardTrainConfig, obs_dim: int, act_dim: int,
                batch: dict, *, train: bool, dropout_key) -> jax.Array:
    """Scores [2, B] of both segments; one dropout key shared by the two (vmap, unbatched key)."""
    module = model_api.build_module(model_cfg, obs_dim, act_dim)
    reduction = model_api.score_reduction(model_cfg)
    # Compute dtype (e.g. bfloat16) is the model config's `dtype`; params stay float32.
    observations = jnp.stack([batch["observations"], batch["observations_2"]])
    actions = jnp.stack([batch["actions"], batch["actions_2"]])
    timesteps = jnp.stack([batch["timestep_1"], batch["timestep_2"]])
    mask = jnp.ones(timesteps.shape, jnp.float32)  # training never has padding (PT)

    rngs = {"dropout": dropout_rng(dropout_key, train_cfg.dropout_prng)}

    def score_one(obs, act, ts, m):
        rewards, aux = module.apply({"params": params}, obs, act, ts, m, train=train, rngs=rngs)
        terms = aux.get("score_terms", rewards) if isinstance(aux, dict) else rewards
        terms = jnp.reshape(terms, ts.shape).astype(jnp.float32)
        return segment_score(terms, m, reduction)

    return jax.vmap(score_one)(observations, actions, timesteps, mask)


def dropout_rng(key: jax.Array, impl: str) -> jax.Array:
    """The key the model's dropout layers draw from: the raw threefry key itself, or (impl "rbg") an
    RBG key made from 4 words of it, so the masks come from XLA's RngBitGenerator."""
    if impl == "threefry":
        return key
    return jax.random.wrap_key_data(jax.random.bits(key, (4,), jnp.uint32), impl="rbg")


def _take(pairs: dict, index: jax.Array) -> dict:
    return {k: jnp.take(v, index, axis=0) for k, v in pairs.items()}


def _metric_sums(scores, labels, weights) -> dict:
    losses = bt_pair_losses(scores[0], scores[1], labels)
    acc = bt_accuracy(scores[0], scores[1], labels, weights)
    return {"loss_sum": (losses * weights).sum(), "n_pairs": weights.sum(),
            "n_correct": acc["n_correct"], "n_decisive": acc["n_decisive"], "n_ties": acc["n_ties"]}


def _finish(sums: dict) -> dict:
    return {"loss": sums["loss_sum"] / jnp.maximum(sums["n_pairs"], 1.0),
            "accuracy": sums["n_correct"] / jnp.maximum(sums["n_decisive"], 1.0),
            "n_ties": sums["n_ties"], "n_pairs": sums["n_pairs"]}


def _update(state: RewardTrainState, params, opt_state, step, batch, weights, dropout_key):
    """One AdamW/Adam step on a (weighted) minibatch; returns new params, opt state, metric sums."""
    def loss_fn(p):
        scores = pair_scores(p, state.model_cfg, state.train_cfg, state.obs_dim, state.act_dim, batch,
                             train=True, dropout_key=dropout_key)
        losses = bt_pair_losses(scores[0], scores[1], batch["labels"])
        return (losses * weights).sum() / jnp.maximum(weights.sum(), 1.0), scores

    (_, scores), grads = jax.value_and_grad(loss_fn, has_aux=True)(params)
    opt_state = set_hyperparams(opt_state, state.train_cfg, state.hparams, step)
    updates, opt_state = make_optimizer(state.train_cfg).update(grads, opt_state, params)
    params = optax.apply_updates(params, updates)
    return params, opt_state, _metric_sums(jax.lax.stop_gradient(scores), batch["labels"], weights)


def _epoch(state: RewardTrainState, pairs: dict):
    n = num_pairs(pairs)
    cfg = state.train_cfg
    if n != cfg.num_query:
        raise PrefMMTInputError(f"{n} training pairs but the train config says num_query={cfg.num_query} "
                                "(it sets PT's schedule arithmetic)", field="num_query", expected=str(n))
    batch_size = cfg.effective_batch_size
    n_batches = math.ceil(n / batch_size)
    next_key, perm_key, dropout_key = jax.random.split(state.key, 3)
    order = jax.random.permutation(perm_key, n)
    slots = jnp.arange(n_batches * batch_size)
    index = order[slots % n].reshape(n_batches, batch_size)
    weights = (slots < n).astype(jnp.float32).reshape(n_batches, batch_size)
    step_keys = jax.random.split(dropout_key, n_batches)

    def body(carry, xs):
        params, opt_state, step = carry
        batch_index, batch_weights, key = xs
        params, opt_state, sums = _update(state, params, opt_state, step, _take(pairs, batch_index),
                                          batch_weights, key)
        return (params, opt_state, step + 1), sums

    (params, opt_state, step), sums = jax.lax.scan(body, (state.params, state.opt_state, state.step),
                                                   (index, weights, step_keys))
    sums = jax.tree_util.tree_map(lambda x: x.sum(0), sums)
    state = state.replace(params=params, opt_state=opt_state, step=step, key=next_key,
                          epoch=state.epoch + 1)
    return state, sums


def _train_epoch(state: RewardTrainState, pairs: dict):
    TRACE_COUNTS["train_epoch"] += 1
    state, sums = _epoch(state, pairs)
    return state, _finish(sums)


def _train_epochs(state: RewardTrainState, pairs: dict, num_epochs):
    TRACE_COUNTS["train_epochs"] += 1

    def body(_, carry):
        st, acc = carry
        st, sums = _epoch(st, pairs)
        return st, jax.tree_util.tree_map(jnp.add, acc, sums)

    zeros = {k: jnp.zeros((), jnp.float32) for k in ("loss_sum", "n_pairs", "n_correct", "n_decisive", "n_ties")}
    state, sums = jax.lax.fori_loop(0, num_epochs, body, (state, zeros))
    return state, _finish(sums)


def _evaluate(state: RewardTrainState, pairs: dict):
    TRACE_COUNTS["evaluate"] += 1
    return _evaluate_params(state.params, state, pairs)


def _evaluate_params(params, state: RewardTrainState, pairs: dict):
    n = num_pairs(pairs)
    batch_size = min(state.train_cfg.batch_size, n)
    n_batches = math.ceil(n / batch_size)
    slots = jnp.arange(n_batches * batch_size)
    index = (slots % n).reshape(n_batches, batch_size)
    weights = (slots < n).astype(jnp.float32).reshape(n_batches, batch_size)
    key = jax.random.PRNGKey(0)  # unused: train=False

    def body(_, xs):
        batch_index, batch_weights = xs
        batch = _take(pairs, batch_index)
        scores = pair_scores(params, state.model_cfg, state.train_cfg, state.obs_dim, state.act_dim, batch,
                             train=False, dropout_key=key)
        return None, _metric_sums(scores, batch["labels"], batch_weights)

    _, sums = jax.lax.scan(body, None, (index, weights))
    return _finish(jax.tree_util.tree_map(lambda x: x.sum(0), sums))


def _train_step(state: RewardTrainState, batch: dict):
    """One update on `batch` as given (PT's `train(batch)`), key split like an epoch."""
    next_key, dropout_key = jax.random.split(state.key)
    weights = jnp.ones(batch["labels"].shape[:1], jnp.float32)
    params, opt_state, sums = _update(state, state.params, state.opt_state, state.step, batch, weights,
                                      dropout_key)
    return state.replace(params=params, opt_state=opt_state, step=state.step + 1, key=next_key), _finish(sums)


# model_cfg, train_cfg, obs_dim, act_dim are static (hashable); hparams and key are traced.
init_state_jit = jax.jit(init_state, static_argnums=(0, 1, 3, 4))
train_epoch = jax.jit(_train_epoch)
train_epochs = jax.jit(_train_epochs)
evaluate = jax.jit(_evaluate)
evaluate_params = jax.jit(_evaluate_params)
train_step = jax.jit(_train_step)

# vmapped over a leading seed / hparams axis of the state; pairs are shared.
train_epoch_many = jax.jit(jax.vmap(_train_epoch, in_axes=(0, None)))
train_epochs_many = jax.jit(jax.vmap(_train_epochs, in_axes=(0, None, None)))
evaluate_many = jax.jit(jax.vmap(_evaluate, in_axes=(0, None)))
evaluate_params_many = jax.jit(jax.vmap(_evaluate_params, in_axes=(0, 0, None)))


def _runs_finite(params) -> jax.Array:
    """bool [R]: every parameter of run r is finite (leading run axis on every leaf)."""
    leaves = jax.tree_util.tree_leaves(params)
    return jnp.stack([jnp.isfinite(x).reshape(x.shape[0], -1).all(axis=1) for x in leaves]).all(axis=0)


def _all_finite(params) -> jax.Array:
    """bool: every parameter of one run is finite."""
    return _runs_finite(jax.tree_util.tree_map(lambda x: x[None], params))[0]


_params_finite = jax.jit(_all_finite)
_runs_finite_jit = jax.jit(_runs_finite)


def _check_runs_finite(name: str, seeds: Sequence[int], finite: np.ndarray, first: int, last: int) -> None:
    """Raise the divergence error naming the seeds whose run stopped being finite (``finite`` [R])."""
    if not finite.all():
        bad = [int(seeds[r]) for r in np.flatnonzero(~finite)]
        raise _diverged(f"{name} reward training of seeds {bad}", first, last, "non-finite loss or parameters")


def _history_row(epoch, step, lr, train_loss, train_acc, held=None) -> dict:
    """One evaluation of one run, as `FitResult.history` holds it; ``held``: (loss, accuracy, ties)."""
    row = {"epoch": int(epoch), "step": int(step), "lr": float(lr), "train_loss": float(train_loss),
           "train_acc": float(train_acc)}
    if held is not None:
        row.update(eval_loss=float(held[0]), eval_acc=float(held[1]), eval_ties=int(held[2]))
    return row


def _diverged(what: str, first: int, last: int, detail: str) -> DivergenceError:
    return DivergenceError(
        f"{what} diverged between epochs {first} and {last} ({detail}); nothing of these epochs is saved. "
        "Lower the learning rate, or check the data for extreme values", field="lr",
        expected="a finite loss and finite parameters")


def _check_not_diverged(state: RewardTrainState, metrics: dict, held: dict | None, first: int, last: int) -> None:
    losses = {"train loss": metrics["loss"]}
    if held is not None:
        losses["held-out loss"] = held["loss"]
    bad = {k: float(v) for k, v in losses.items() if not is_finite_number(v)}
    if bad or not bool(_params_finite(state.params)):
        leaves = nonfinite_leaves(state.params)
        detail = ", ".join([f"{k} {v}" for k, v in bad.items()] +
                           ([f"{len(leaves)} parameter arrays hold NaN/inf, first {leaves[0]}"] if leaves else []))
        raise _diverged(model_api.model_name(state.model_cfg) + " reward training", first, last, detail)


_learning_rate_jit = jax.jit(learning_rate)
_learning_rate_many = jax.jit(jax.vmap(learning_rate))


def _train_and_evaluate(state: RewardTrainState, best_params, best_loss, best_epoch, train_pairs: dict,
                        eval_pairs: dict | None, lengths: jax.Array):
    """Evaluations in one scan: ``lengths[k]`` epochs, then the held-out evaluation and the keep of the
    best params, all on the device. A length of 0 pads a chunk to its fixed size: no epoch, nothing
    kept (its row is dropped by the caller). Returns the carry and one row of metrics per step."""
    def body(carry, n):
        st, kept, kept_loss, kept_epoch = carry
        st, train_m = _train_epochs(st, train_pairs, n)
        held = _evaluate_params(st.params, st, eval_pairs) if eval_pairs is not None else None
        selection = held["loss"] if held is not None else train_m["loss"]
        improved = (selection < kept_loss) & (n > 0)       # strictly lower: of equal losses the earliest stays
        kept = jax.tree_util.tree_map(lambda new, old: jnp.where(improved, new, old), st.params, kept)
        finite = _all_finite(st.params) & jnp.isfinite(train_m["loss"])
        row = {"epoch": st.epoch, "step": st.step, "lr": learning_rate(st), "train_loss": train_m["loss"],
               "train_acc": train_m["accuracy"]}
        if held is not None:
            finite = finite & jnp.isfinite(held["loss"])
            row.update(eval_loss=held["loss"], eval_acc=held["accuracy"], eval_ties=held["n_ties"])
        row["finite"] = finite
        return (st, kept, jnp.where(improved, selection, kept_loss), jnp.where(improved, st.epoch, kept_epoch)), row

    return jax.lax.scan(body, (state, best_params, best_loss, best_epoch), lengths)


# vmapped over runs; the pairs and the chunk's epoch counts are shared
_train_and_evaluate_many = jax.jit(jax.vmap(_train_and_evaluate, in_axes=(0, 0, 0, 0, None, None, None)))

# a chunk of evaluations per device call: the progress bar moves about this many times a fit
CALLS_PER_FIT = 20


def init_many(model_cfg, train_cfg: RewardTrainConfig, hparams: RewardHparams, obs_dim: int, act_dim: int,
              seeds: Sequence[int]) -> RewardTrainState:
    """A stacked state: one run per seed. `hparams` scalars are shared; arrays of length len(seeds)
    give each run its own (the sweep axis)."""
    keys = jnp.stack([jax.random.PRNGKey(int(s)) for s in seeds])
    hp = check_reward_hparams(hparams).as_arrays()
    hp = jax.tree_util.tree_map(lambda v: jnp.broadcast_to(v, (len(seeds),)), hp)
    return _init_program(model_cfg, train_cfg, int(obs_dim), int(act_dim))(keys, hp)


@functools.lru_cache(maxsize=32)
def _init_program(model_cfg, train_cfg: RewardTrainConfig, obs_dim: int, act_dim: int):
    """init_many's compiled program, one per configuration: a new closure each call would compile
    again (seconds on a CPU, tens of seconds for the paper models on a GPU)."""
    def one(key, hparams_one):
        return init_state(model_cfg, train_cfg, hparams_one, obs_dim, act_dim, key)

    return jax.jit(jax.vmap(one))


# ---------------------------------------------------------------------------------------------
# fit


@dataclasses.dataclass
class FitResult:
    state: RewardTrainState      # the final state (stacked over seeds for fit_many_seeds)
    best_params: Any             # lowest held-out loss params (per seed when stacked)
    best_epoch: Any              # int, or np.ndarray[int] per seed
    best_loss: Any
    history: list                # one dict per evaluation (per-seed lists when stacked)
    stopped_early: bool = False


def _event_epochs(train_cfg: RewardTrainConfig, ckpt_every: int) -> list[int]:
    events = set(range(train_cfg.eval_every, train_cfg.n_epochs + 1, train_cfg.eval_every))
    if ckpt_every:
        events |= set(range(ckpt_every, train_cfg.n_epochs + 1, ckpt_every))
    events.add(train_cfg.n_epochs)
    return sorted(events)


def _progress(total: int, initial: int, enabled: bool, desc: str):
    from prefmmt_jax.progress import progress_bar
    return progress_bar(total=total, initial=initial, progress=enabled, desc=desc, unit="epoch", leave=False)


def fit(model_cfg, train_cfg: RewardTrainConfig, hparams: RewardHparams, train_pairs: dict,
        eval_pairs: dict | None = None, *, seed: int | Any = 0, ckpt_dir: str | None = None,
        ckpt_every: int | None = None, stop_after: int | None = None, progress: bool = True,
        on_eval: Callable[[dict], None] | None = None) -> FitResult:
    """Train for `train_cfg.n_epochs` epochs; evaluate every `eval_every`; keep the best params.

    With `ckpt_dir`, a resume checkpoint is written every `ckpt_every` epochs (default
    `train_cfg.ckpt_every`, or every evaluation when that is 0) and at the end, and an existing one
    is resumed from: the result equals an uninterrupted run. `stop_after` ends this call after that
    many epochs (a time slice of a longer job; resume with the same arguments).
    """
    from prefmmt_jax.training import checkpoint as ckpt

    check_reward_hparams(hparams)
    train_pairs = prepare_pairs(train_pairs, source="train pairs")
    eval_pairs = prepare_pairs(eval_pairs, source="held-out pairs") if eval_pairs is not None else None
    warn_uninformative_pairs(train_pairs, eval_pairs)
    obs_dim = int(train_pairs["observations"].shape[-1])
    act_dim = int(train_pairs["actions"].shape[-1])
    if ckpt_every is None:
        ckpt_every = train_cfg.ckpt_every or train_cfg.eval_every
    ckpt_every = ckpt_every if ckpt_dir else 0

    history: list[dict] = []
    best_params, best_loss, best_epoch, bad_evals = None, math.inf, 0, 0
    restored = ckpt.load_latest_checkpoint(ckpt_dir, expect=(model_cfg, train_cfg, obs_dim, act_dim, hparams)) \
        if ckpt_dir else None
    if restored is not None:
        state, best_params = restored.state, restored.best_params
        history, best_loss, best_epoch = restored.history, restored.best_loss, restored.best_epoch
        bad_evals = restored.extra.get("bad_evals", 0)
        if restored.extra.get("stopped_early"):
            return FitResult(state, best_params, best_epoch, best_loss, history, True)
    else:
        state = init_state_jit(model_cfg, train_cfg, hparams, obs_dim, act_dim, as_raw_key(seed))
    done = int(state.epoch)
    stopped_early = False
    last_stop = train_cfg.n_epochs if stop_after is None else min(train_cfg.n_epochs, done + stop_after)
    bar = _progress(train_cfg.n_epochs, done, progress, f"{model_api.model_name(model_cfg)} reward")
    try:
        for event in _event_epochs(train_cfg, ckpt_every):
            if event <= done:
                continue
            if event > last_stop:
                break
            state, train_metrics = train_epochs(state, train_pairs, jnp.int32(event - done))
            is_eval = event % train_cfg.eval_every == 0 or event == train_cfg.n_epochs
            held = evaluate(state, eval_pairs) if is_eval and eval_pairs is not None else None
            _check_not_diverged(state, train_metrics, held, done, event)
            bar.update(event - done)
            done = event
            if is_eval:
                selection = float(held["loss"]) if held is not None else float(train_metrics["loss"])
                row = {"epoch": event, "step": int(state.step), "lr": float(_learning_rate_jit(state)),
                       "train_loss": float(train_metrics["loss"]), "train_acc": float(train_metrics["accuracy"])}
                if held is not None:
                    row.update(eval_loss=float(held["loss"]), eval_acc=float(held["accuracy"]),
                               eval_ties=int(held["n_ties"]))
                history.append(row)
                # PT's EarlyStopping: an evaluation counts as progress only if it beats the best
                # loss seen so far by min_delta.
                if selection < best_loss - train_cfg.min_delta:
                    bad_evals = 0
                else:
                    bad_evals += 1
                if selection < best_loss:
                    best_loss, best_epoch = selection, event
                    best_params = state.params
                bar.set_postfix(train=f"{row['train_loss']:.3f}",
                                held=f"{row.get('eval_loss', float('nan')):.3f}")
                if on_eval is not None:
                    on_eval(row)
                if train_cfg.early_stop and bad_evals >= train_cfg.patience:
                    stopped_early = True
            if ckpt_dir and (stopped_early or event == train_cfg.n_epochs or
                             (ckpt_every and event % ckpt_every == 0)):
                ckpt.save_checkpoint(ckpt_dir, state, best_params=best_params, history=history,
                                     best_loss=best_loss, best_epoch=best_epoch,
                                     extra={"bad_evals": bad_evals, "stopped_early": stopped_early})
            if stopped_early:
                break
    finally:
        bar.close()
    if best_params is None:
        best_params = state.params
    return FitResult(state, best_params, best_epoch, best_loss, history, stopped_early)


def fit_many_seeds(model_cfg, train_cfg: RewardTrainConfig, hparams: RewardHparams, train_pairs: dict,
                   eval_pairs: dict | None = None, *, seeds: Sequence[int] = (0,),
                   progress: bool = True, mesh=None, fused: bool = True) -> FitResult:
    """`fit` for several seeds (and per-seed hparams) in one vmapped program. No checkpoints.

    The seed axis is the run axis of `prefmmt_jax.parallel`: it is padded to a multiple of the
    mesh size and sharded over `mesh` (default: every device; one device runs unchanged), the
    pairs are replicated, and the padding is dropped from the result.

    ``fused=True``: training, the held-out evaluations and the keep of the best params run in one
    scan on the device, ``CALLS_PER_FIT`` calls a fit (`_train_and_evaluate`); ``False``: one call
    and one host round trip per evaluation (the same updates and the same kept epoch; the baseline
    of `experiments/bench_row_cost.py`)."""
    from prefmmt_jax import parallel as par

    check_reward_hparams(hparams)
    train_pairs = prepare_pairs(train_pairs, source="train pairs")
    eval_pairs = prepare_pairs(eval_pairs, source="held-out pairs") if eval_pairs is not None else None
    warn_uninformative_pairs(train_pairs, eval_pairs)
    obs_dim = int(train_pairs["observations"].shape[-1])
    act_dim = int(train_pairs["actions"].shape[-1])
    n_runs = len(seeds)
    mesh = par.run_mesh() if mesh is None else mesh
    state, _ = par.pad_runs(init_many(model_cfg, train_cfg, hparams, obs_dim, act_dim, seeds), par.mesh_size(mesh))
    state = par.shard_runs(state, mesh)
    train_pairs = par.replicate(train_pairs, mesh)
    eval_pairs = par.replicate(eval_pairs, mesh) if eval_pairs is not None else None
    n_padded = int(state.step.shape[0])
    if fused:
        return _fit_fused(model_cfg, train_cfg, state, train_pairs, eval_pairs, seeds, progress, mesh)
    best_params = state.params
    best_loss = np.full(n_padded, np.inf)
    best_epoch = np.zeros(n_padded, np.int64)
    history: list[list[dict]] = [[] for _ in range(n_runs)]
    done = 0
    bar = _progress(train_cfg.n_epochs, 0, progress, f"{model_api.model_name(model_cfg)} x{n_runs} seeds")
    try:
        for event in _event_epochs(train_cfg, 0):
            state, train_metrics = train_epochs_many(state, train_pairs, jnp.int32(event - done))
            bar.update(event - done)
            first, done = done, event
            held = evaluate_many(state, eval_pairs) if eval_pairs is not None else None
            train_metrics, held = jax.device_get((train_metrics, held))
            finite = np.asarray(jax.device_get(_runs_finite_jit(state.params)))[:n_runs]
            for part in [train_metrics] + ([held] if held is not None else []):
                finite = finite & np.isfinite(np.asarray(part["loss"]))[:n_runs]
            _check_runs_finite(model_api.model_name(model_cfg), seeds, finite, first, event)
            selection = np.asarray(held["loss"] if held is not None else train_metrics["loss"])
            improved = selection < best_loss
            best_loss = np.where(improved, selection, best_loss)
            best_epoch = np.where(improved, event, best_epoch)
            mask = par.shard_runs(jnp.asarray(improved), mesh)
            best_params = jax.tree_util.tree_map(
                lambda new, old: jnp.where(mask.reshape((-1,) + (1,) * (new.ndim - 1)), new, old),
                state.params, best_params)
            lr = np.asarray(jax.device_get(_learning_rate_many(state)))
            steps = np.asarray(jax.device_get(state.step))
            for r in range(n_runs):
                history[r].append(_history_row(
                    event, steps[r], lr[r], train_metrics["loss"][r], train_metrics["accuracy"][r],
                    None if held is None else (held["loss"][r], held["accuracy"][r], held["n_ties"][r])))
    finally:
        bar.close()
    state, best_params = par.unpad((state, best_params), n_runs)
    return FitResult(state, best_params, best_epoch[:n_runs], best_loss[:n_runs], history)


def _fit_fused(model_cfg, train_cfg: RewardTrainConfig, state: RewardTrainState, train_pairs: dict,
               eval_pairs: dict | None, seeds: Sequence[int], progress: bool, mesh) -> FitResult:
    """`fit_many_seeds`'s loop as chunks of `_train_and_evaluate_many` (state already padded and
    sharded): the host sees each chunk's rows once, for the history, the progress bar and the
    divergence check."""
    from prefmmt_jax import parallel as par

    n_runs = len(seeds)
    n_padded = int(state.step.shape[0])
    events = _event_epochs(train_cfg, 0)
    lengths = np.diff(np.asarray([0] + events, np.int32))
    per_call = max(1, math.ceil(len(events) / CALLS_PER_FIT))
    chunks = [lengths[i:i + per_call] for i in range(0, len(lengths), per_call)]
    carry = (state, state.params, par.shard_runs(jnp.full((n_padded,), jnp.inf, jnp.float32), mesh),
             par.shard_runs(jnp.zeros((n_padded,), jnp.int32), mesh))
    history: list[list[dict]] = [[] for _ in range(n_runs)]
    name = model_api.model_name(model_cfg)
    done = 0
    bar = _progress(train_cfg.n_epochs, 0, progress, f"{name} x{n_runs} seeds")
    try:
        for chunk in chunks:
            padded = np.zeros(per_call, np.int32)      # one compiled chunk size for every call
            padded[:len(chunk)] = chunk
            carry, rows = _train_and_evaluate_many(*carry, train_pairs, eval_pairs, jnp.asarray(padded))
            rows = jax.device_get(rows)                # [R, per_call] each
            for k in range(len(chunk)):
                first, done = done, done + int(chunk[k])
                _check_runs_finite(name, seeds, np.asarray(rows["finite"][:n_runs, k]), first, done)
                for r in range(n_runs):
                    held = None if eval_pairs is None else tuple(rows[f][r, k] for f in ("eval_loss", "eval_acc",
                                                                                         "eval_ties"))
                    history[r].append(_history_row(rows["epoch"][r, k], rows["step"][r, k], rows["lr"][r, k],
                                                   rows["train_loss"][r, k], rows["train_acc"][r, k], held))
            bar.update(int(chunk.sum()))
    finally:
        bar.close()
    state, best_params, best_loss, best_epoch = par.unpad(carry, n_runs)
    return FitResult(state, best_params, np.asarray(best_epoch, np.int64), np.asarray(best_loss, np.float64),
                     history)
