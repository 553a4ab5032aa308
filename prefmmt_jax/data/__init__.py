"""Files and preference data: D4RL HDF5, Minari datasets, PT / Uni-RLHF label files, our label
format, query batches, teacher."""
from prefmmt_jax.data.atomic import atomic_path, atomic_write_bytes
from prefmmt_jax.data.d4rl import (check_d4rl_dict, dones_float, load_d4rl_hdf5, qlearning_dataset,
                                   split_into_trajectories, trajectory_bounds, trajectory_ids,
                                   validate_episodes, write_d4rl_hdf5)
from prefmmt_jax.data.labels import (PreferenceLabels, load_labels, load_pt_labels, raw_to_targets,
                                     save_labels, select_queries, write_pt_labels)
from prefmmt_jax.data.minari import load_minari, write_minari
from prefmmt_jax.data.queries import (EpisodeCrossingWarning, crossing_report, episode_bounds,
                                      make_pair_batch, sample_query_pairs)
from prefmmt_jax.data.sources import find_labels, load_label_source, load_offline_dataset
from prefmmt_jax.data.teacher import scripted_labels, segment_returns
from prefmmt_jax.data.unirlhf import load_unirlhf_labels

__all__ = [
    "atomic_path", "atomic_write_bytes",
    "check_d4rl_dict", "dones_float", "load_d4rl_hdf5", "qlearning_dataset",
    "split_into_trajectories", "trajectory_bounds", "trajectory_ids", "validate_episodes",
    "write_d4rl_hdf5", "load_minari", "write_minari", "load_offline_dataset",
    "find_labels", "load_label_source", "load_unirlhf_labels",
    "PreferenceLabels", "load_labels", "load_pt_labels", "raw_to_targets", "save_labels",
    "select_queries", "write_pt_labels",
    "EpisodeCrossingWarning", "crossing_report", "episode_bounds", "make_pair_batch",
    "sample_query_pairs",
    "scripted_labels", "segment_returns",
]
