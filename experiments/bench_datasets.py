"""Dataset build wall-clock (full preset on the GPU) and rollout throughput: the fused
``lax.scan`` collector vs a per-step jitted loop, measured in the same run.

    python experiments/bench_datasets.py                  # GPU: full preset, hopper + walker2d + MetaWorld
    python experiments/bench_datasets.py --quick          # CPU smoke: `test` preset, hopper + drawer-open
    python experiments/bench_datasets.py --out DIR        # keep the data (default: a temp dir)
    python experiments/bench_datasets.py --mjx-impl warp  # locomotion data on MJX's Warp backend

A killed or time-limited build resumes: run it again with the same ``--out`` (SAC goes on
from its last checkpoint). Each call is logged in ``<out>/<preset>/bench_calls.json``; the build's
wall-clock is their sum (each call's compiles included). SAC's curve per task (eval return against
transitions and training seconds) comes from the build's own checkpoints.

Prints per-piece seconds (from the build manifest) and one JSON line at the end.
"""
from __future__ import annotations

import argparse
import json
import os
import signal
import tempfile
import time
import sys

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))  # run from a checkout

import jax
import jax.numpy as jnp

from bench_sac import TARGETS   # same directory: the expert-ish returns
from prefmmt_jax.data.atomic import atomic_write_bytes
from prefmmt_jax.envs.wrappers import AutoReset, EpisodeLimit, VmapWrapper
from prefmmt_jax.generate import api
from prefmmt_jax.generate.locomotion import MJX_IMPLS, build_solver, make_task_env
from prefmmt_jax.generate.manifest import Manifest
from prefmmt_jax.generate.presets import get_preset
from prefmmt_jax.rl import sac
from prefmmt_jax.rl.networks import TanhGaussianPolicy


def rollout_throughput(task: str, preset, n_steps: int, mjx_impl: str = "jax"):
    """(fused env-steps/s, per-step env-steps/s) for the dataset collector's lane count."""
    loco = preset.locomotion
    env = make_task_env(task, loco.episode_length, solver=build_solver(loco, mjx_impl))
    lanes = loco.rollout_envs
    actor = TanhGaussianPolicy(hidden_dims=loco.sac.hidden_dims, action_dim=env.action_size)
    params = actor.init_params(jax.random.PRNGKey(0), env.observation_size)
    reset, rollout = sac.make_rollout_fn(env, loco.sac.hidden_dims, lanes, n_steps, loco.episode_length)
    carry = reset(jax.random.PRNGKey(1))
    carry, traj = rollout(params, carry, jnp.int32(sac.MODE_SAMPLE))
    jax.block_until_ready(traj["rewards"])
    t0 = time.perf_counter()
    carry, traj = rollout(params, carry, jnp.int32(sac.MODE_SAMPLE))
    jax.block_until_ready(traj["rewards"])
    fused = n_steps * lanes / (time.perf_counter() - t0)

    benv = VmapWrapper(AutoReset(EpisodeLimit(env, loco.episode_length)), batch_size=lanes)

    @jax.jit
    def one(state, key):
        act = actor.sample(params, state.obs, key)
        return benv.step(state, act)

    state = carry.env_state
    keys = jax.random.split(jax.random.PRNGKey(2), n_steps + 1)
    state = one(state, keys[0])
    jax.block_until_ready(state.obs)
    t0 = time.perf_counter()
    for k in keys[1:]:
        state = one(state, k)
    jax.block_until_ready(state.obs)
    base = n_steps * lanes / (time.perf_counter() - t0)
    return fused, base


def _calls_log(path: str, entry=None):
    """The build's calls so far (a resumed build spans several)."""
    calls = json.load(open(path)) if os.path.exists(path) else []
    if entry is not None:
        calls.append(entry)
        atomic_write_bytes(path, json.dumps(calls, indent=1).encode())
    return calls


def sac_curves(root: str):
    """Per locomotion task: SAC's checkpoints (transitions, eval return, training seconds summed
    over resumed calls) and the first one at the expert-ish target of bench_sac. Read from the
    per-checkpoint records, so a call cut off inside SAC still reports the curve so far."""
    out = {}
    for task in TARGETS:
        folder = os.path.join(root, "sac", task)
        names = sorted(f for f in os.listdir(folder) if f.endswith(".msgpack.json")) if os.path.isdir(folder) else []
        if not names:
            continue
        ckpts = [json.load(open(os.path.join(folder, f))) for f in names]
        hit = next((c for c in ckpts if c["eval_return"] >= TARGETS[task]), None)
        out[task] = {"target_return": TARGETS[task],
                     "seconds_to_target": hit and hit.get("train_seconds"),
                     "transitions_to_target": hit and hit["transitions"],
                     "final_eval_return": ckpts[-1]["eval_return"],
                     "train_seconds": ckpts[-1].get("train_seconds"),
                     "curve": [(c["transitions"], round(c["eval_return"], 1), c.get("train_seconds"))
                               for c in ckpts]}
    return out


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--quick", action="store_true")
    p.add_argument("--out", default=None, help="build here (keep it to resume a killed build)")
    p.add_argument("--tasks", nargs="+", default=None)
    p.add_argument("--mjx-impl", choices=MJX_IMPLS, default="jax",
                   help="MJX backend of the locomotion data (warp needs warp-lang)")
    p.add_argument("--skip-throughput", action="store_true",
                   help="no rollout ratio (a later call of a resumed build has printed it)")
    args = p.parse_args(argv)
    preset_name = "test" if args.quick else "full"
    preset = get_preset(preset_name)
    tasks = args.tasks or (["hopper-medium-replay", "drawer-open"] if args.quick else list(api.TABLE1_TASKS))
    ratio = {}
    # the collector of the build's first locomotion task (a walker2d call measures walker2d's)
    loco = [base for domain, base, _ in map(api.parse_task, tasks) if domain == "locomotion"]
    if not args.skip_throughput and loco:
        fused, base = rollout_throughput(loco[0], preset, 100 if args.quick else 1000, args.mjx_impl)
        print(f"rollout {loco[0]} x{preset.locomotion.rollout_envs} lanes: fused {fused:.0f} env-steps/s vs "
              f"per-step {base:.0f} -> x{fused / base:.2f}", flush=True)
        ratio = {"rollout_task": loco[0], "rollout_fused_env_steps_per_s": round(fused, 1),
                 "rollout_baseline_env_steps_per_s": round(base, 1), "rollout_speedup": round(fused / base, 3)}
    out = args.out or tempfile.mkdtemp(prefix="prefmmt_bench_datasets_")
    root = os.path.join(out, preset_name)
    calls_path = os.path.join(root, "bench_calls.json")

    wall, start = time.time(), time.perf_counter()

    def log_call(finished):
        os.makedirs(root, exist_ok=True)
        calls = _calls_log(calls_path, {"started": wall, "seconds": round(time.perf_counter() - start, 1),
                                        "tasks": tasks, "mjx_impl": args.mjx_impl, "finished": finished})
        print(f"this call: {calls[-1]['seconds']}s; calls so far: {len(calls)}, "
              f"{sum(c['seconds'] for c in calls):.0f}s in all", flush=True)
        curves = sac_curves(root)
        print(json.dumps({"sac": curves}), flush=True)
        return calls, curves

    def stop(signum, frame):
        # `timeout` sends SIGTERM: log this call, then leave at once. Raising instead would unwind
        # through whatever C frame is running; inside a Warp FFI callback that crashed the process
        # before the log was written (H100, 2026-12-13). SAC resumes from its last checkpoint's file.
        log_call(False)
        os._exit(128 + signum)

    signal.signal(signal.SIGTERM, stop)
    try:
        api.build(preset_name, tasks, out, progress=True, mjx_impl=args.mjx_impl)
    except BaseException:   # the build raised: still log the call
        log_call(False)
        raise
    calls, curves = log_call(True)
    manifest = Manifest(root)
    pieces = {k: v.get("info", {}).get("seconds") for k, v in manifest.pieces.items()}
    for name, secs in pieces.items():
        print(f"  {name}: {secs}s")
    sizes = {}
    for name, entry in manifest.pieces.items():
        for rel in entry["outputs"]:
            if rel.endswith(".hdf5"):
                sizes[rel] = os.path.getsize(os.path.join(root, rel))
    print(json.dumps({"backend": jax.default_backend(), "device": str(jax.devices()[0]), "preset": preset_name,
                      "tasks": tasks, "mjx_impl": args.mjx_impl, "build_seconds_all_calls": round(sum(c["seconds"] for c in calls), 1),
                      "calls": len(calls), "piece_seconds": pieces, "sac": curves,
                      "hdf5_bytes": sizes, **ratio, "out": out}))


if __name__ == "__main__":
    main()
