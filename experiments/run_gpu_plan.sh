#!/usr/bin/env bash
# The GPU benchmark plan in named steps, for a machine with an NVIDIA GPU and the package installed
# (README: `pip install -e ".[cuda,warp]"`, `envs` for the MJX steps). Installs nothing itself. Each
# script runs under its own time limit (a stuck row cannot hold up the others) with its log in the
# logs folder; the plan's own log is plan.log there.
#
#   bash experiments/run_gpu_plan.sh [--logs DIR] [--build DIR] STEP...   # steps run in the order given
#
#   --logs DIR    where the logs go (default gpu_logs/)
#   --build DIR   where datasets_* build and SAC keeps its resume files (default /tmp/prefmmt_build);
#                 rerun a step with the same DIR to resume it
#
# Steps (BENCHMARKS.md has the figures each one measured):
#   reward training   rt_prefmmt, rt_prefmmt_rbg, rt_floor (PrefMMT's matmuls alone), rt_pt; group: reward
#   IQL               iql (tree vs flat Adam, bf16, vmapped)
#   MJX locomotion    mjx_hopper, mjx_walker2d (group: mjx); mjx_hopper_warp, mjx_walker2d_warp,
#                     mjx_latency (hopper at SAC's 16 lanes on Warp vs the naive JAX step)
#   AntMaze           line_search (8 vs the XML's 50 on the ant: speed and fidelity), antmaze_probe
#                     (medium at 1024 envs + the 1M-transition collection), antmaze_goal_reacher (the
#                     full preset's low-level SAC), antmaze_solver (solver levers), antmaze_large,
#                     antmaze_medium_full (group: antmaze, 4096 envs)
#   SAC and data      sac_hopper, sac_hopper_warp (SAC to expert), datasets (the full preset build),
#                     datasets_hopper / datasets_walker2d / datasets_metaworld (the build by family)
#   several GPUs      sharding
# Environment: MJX_IMPL=warp builds datasets_* on MJX's Warp backend (in <build>_warp, so a JAX build
# is kept). DATASETS_LIMIT, GOAL_REACHER_LIMIT, LATENCY_LIMIT override those steps' limits (0: none).
set -o pipefail
cd "$(dirname "$0")/.."
LOGS=gpu_logs
BUILD=/tmp/prefmmt_build
steps=()
while [ $# -gt 0 ]; do
  case "$1" in
    --logs) LOGS=${2:?--logs needs a folder}; shift 2 ;;
    --build) BUILD=${2:?--build needs a folder}; shift 2 ;;
    -h|--help) sed -n '2,26p' "$0"; exit 0 ;;
    -*) echo "unknown option $1" >&2; exit 2 ;;
    *) steps+=("$1"); shift ;;
  esac
done
mkdir -p "$LOGS"
export PYTHONPATH="$PWD${PYTHONPATH:+:$PYTHONPATH}" PYTHONUNBUFFERED=1

log() { echo "== $(date -u +%H:%M:%S) $*" | tee -a "$LOGS/plan.log"; }
run() {  # run NAME SECONDS CMD...   (SECONDS 0: no limit)
  local name=$1 limit=$2; shift 2
  log "$name (limit ${limit}s): $*"
  timeout "$limit" "$@" 2>&1 | tee "$LOGS/$name.log"
  log "$name rc=$?"
}
need_warp() {
  python -c "import warp" >/dev/null 2>&1 && return 0
  log "warp-lang is not installed (pip install -e \".[cuda,warp]\"): step skipped"
  return 1
}

{ nvidia-smi --query-gpu=name,memory.total --format=csv,noheader 2>&1 || echo "no nvidia-smi"; } | tee -a "$LOGS/plan.log"
RT=experiments/bench_reward_training.py
expand() {  # groups -> single runs
  case "$1" in
    reward) echo rt_prefmmt rt_prefmmt_rbg rt_pt ;;
    mjx) echo mjx_hopper mjx_walker2d ;;
    antmaze) echo antmaze_large antmaze_medium_full ;;
    *) echo "$1" ;;
  esac
}
for step in $(for s in "${steps[@]}"; do expand "$s"; done); do
  case "$step" in
    rt_prefmmt) run $step 170 python $RT --models PrefMMT --pairs 100,256 --dtypes bfloat16 --steps 200 \
      --baseline_steps 30 ;;
    rt_prefmmt_rbg) run $step 110 python $RT --models PrefMMT --pairs 100 --dtypes bfloat16 --steps 300 \
      --skip_baseline --dropout_prng rbg ;;
    rt_floor) run $step 120 python $RT --models PrefMMT --pairs 100 --dtypes bfloat16 --steps 200 \
      --skip_baseline --floor ;;
    rt_pt) run $step 100 python $RT --models PT --pairs 256,100 --dtypes bfloat16 --steps 300 --baseline_steps 50 ;;
    iql)
      run iql_flat 95 python experiments/bench_iql.py --dtypes bfloat16 --unrolls 4 --runs 256 --skip_cpl --flat_adam
      run iql_tree 35 python experiments/bench_iql.py --dtypes bfloat16 --unrolls 4 --runs none --skip_cpl ;;
    mjx_hopper) run $step 200 python experiments/bench_mjx_envs.py --envs hopper --batch-sizes 131072 \
      --presets default it4_floor --plan full --max-seconds 190 ;;
    mjx_hopper_warp) need_warp && run $step 330 python experiments/bench_mjx_envs.py --envs hopper \
      --batch-sizes 65536 --presets it4_floor default --plan full --impl warp jax --max-seconds 300 ;;
    mjx_walker2d_warp) need_warp && run $step 200 python experiments/bench_mjx_envs.py --envs walker2d \
      --batch-sizes 65536 --presets xml --plan full --impl warp --max-seconds 190 ;;
    mjx_latency) need_warp && run $step ${LATENCY_LIMIT:-200} python experiments/bench_mjx_envs.py \
      --envs hopper --batch-sizes 16 --presets xml --plan full --impl warp --max-seconds 190 ;;
    mjx_walker2d) run $step 330 python experiments/bench_mjx_envs.py --envs walker2d --batch-sizes 65536 \
      --presets default --plan full --max-seconds 320 ;;
    line_search) run $step 330 python experiments/bench_line_search.py --envs ant_floor antmaze \
      --lanes 512 --ls 8 --steps 50 ;;
    antmaze_large) run $step 540 python experiments/bench_antmaze.py --mazes large --batches 4096 \
      --variants optimised naive ;;
    antmaze_probe)
      run antmaze_rows 360 python experiments/bench_antmaze.py --mazes medium --batches 1024 --steps 20 \
        --isolate 170 --variants optimised naive --skip-dataset
      run antmaze_dataset 400 python experiments/bench_antmaze.py --dataset-only --dataset-preset full ;;
    antmaze_goal_reacher) run $step ${GOAL_REACHER_LIMIT:-0} python experiments/bench_antmaze.py --goal-reacher full ;;
    antmaze_solver) run $step 400 python experiments/bench_antmaze.py --mazes medium --batches 1024 4096 \
      --steps 20 --isolate 95 --variants optimised naive cells+ls50 cells+it4 --skip-dataset ;;
    antmaze_medium_full) run $step 540 python experiments/bench_antmaze.py --mazes medium --batches 4096 \
      --variants optimised naive --dataset-preset full ;;
    sac_hopper) run $step 0 python experiments/bench_sac.py --tasks hopper --measure-steps 500 \
      --resume-dir "$BUILD/sac_resume" ;;
    sac_hopper_warp) need_warp && run $step 0 python experiments/bench_sac.py --tasks hopper \
      --measure-steps 500 --impl warp --resume-dir "$BUILD/sac_resume_warp" ;;
    datasets) run $step ${DATASETS_LIMIT:-0} python experiments/bench_datasets.py --out "$BUILD" ;;
    datasets_hopper|datasets_walker2d|datasets_metaworld)
      # the full build, task family by task family; a run cut off (by its limit or a kill) resumes
      # when the same step runs again with the same --build (SAC from its last checkpoint); the
      # rollout ratio is measured by the first run only
      case "$step" in
        datasets_hopper) tasks="hopper-medium-replay hopper-medium-expert" ;;
        datasets_walker2d) tasks="walker2d-medium-replay walker2d-medium-expert" ;;
        *) tasks="sweep-into drawer-open button-press window-close" ;;
      esac
      impl=${MJX_IMPL:-jax}; dir=$BUILD; [ "$impl" = warp ] && dir=${BUILD}_warp
      skip=""; [ -f "$dir/full/bench_calls.json" ] && skip="--skip-throughput"
      { [ "$impl" = jax ] || need_warp; } && run $step ${DATASETS_LIMIT:-0} \
        python experiments/bench_datasets.py --out "$dir" --tasks $tasks --mjx-impl $impl $skip ;;
    sharding) run $step 300 python experiments/bench_sharding.py ;;
    *) echo "unknown step $step" >&2; exit 2 ;;
  esac
done
log "plan done"
