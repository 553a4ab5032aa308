"""Policies: IQL and CPL (offline), SAC (online), and PT-style reward relabelling.

  networks.py  MLP, twin critic, value critic, IQL's NormalTanhPolicy, SAC's TanhGaussianPolicy
  iql.py       IQL as pure functions over an explicit state; fused `lax.scan` chunks, vmapped runs
  cpl.py       Contrastive Preference Learning straight from preference pairs
  relabel.py   PT's windowed relabelling of every transition and PT's reward normalisation
  replay.py    device-resident datasets and on-device minibatch sampling
  sac.py       SAC (online, MJX envs): `train_sac` and every public name of sac_learner.py (configs,
               update, fused chunk), sac_rollout.py (rollouts, evaluation) and sac_checkpoint.py (files)

Submodules are imported on use (`from prefmmt_jax.rl import iql`), so importing this package is cheap.
"""
