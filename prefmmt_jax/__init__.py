"""prefmmt_jax: preference-based reward models and offline RL in pure-functional JAX/Flax.

Sub-packages, one job each:
  models/       reward models (PrefMMT, PrefIntra, PrefInter, PT, MR, PrefLSTM) and their registry
  data/         D4RL HDF5 files, Minari datasets, PT and Uni-RLHF label files, our label format,
                query batches, scripted teacher
  training/     Bradley-Terry loss, the jitted reward-training loop, checkpoints
  compat/       drop-in wrapper and checkpoint export for Preference Transformer pipelines
  envs/         MJX hopper / walker2d / antmaze, batched MetaWorld, evaluation
  rl/           IQL, CPL, SAC and PT-style reward relabelling
  analysis/     trained reward models against teachers (the paper's Fig. 3) and their attention (Fig. 4)
  generate/     behaviour policies, D4RL-format dataset recipes and preference labels made here
  table1/       Table 1: declarative sweep config, resumable runner, slices, tables and plots
  provenance.py what produced a result: package version, commit, library versions, device, time
  tracking.py   a run's config.json and metrics.csv, optional TensorBoard / W&B
  cli_common.py the one command-line convention of the CLIs
  labels_fetch.py  download of PT's human labels (prefmmt-fetch-labels)
"""
__version__ = "0.1.0"
