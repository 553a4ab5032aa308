"""Data made here: SAC behaviour policies on MJX, D4RL-format locomotion recipes, MetaWorld
scripted+noise datasets, simulated teachers and their preference labels.

Entry points: ``python -m prefmmt_jax.generate.cli --preset tiny|full`` (console script
``prefmmt-datasets``) and ``prefmmt_jax.generate.api.ensure_task_data(task, preset, cache_dir)``.
"""
