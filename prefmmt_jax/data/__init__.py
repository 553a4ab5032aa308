"""Files and preference data: D4RL HDF5, PT label files, our label format, query batches, teacher."""
from prefmmt_jax.data.atomic import atomic_path, atomic_write_bytes
from prefmmt_jax.data.d4rl import (check_d4rl_dict, dones_float, load_d4rl_hdf5, qlearning_dataset,
                                   split_into_trajectories, trajectory_bounds, trajectory_ids,
                                   validate_episodes, write_d4rl_hdf5)
from prefmmt_jax.data.labels import (PreferenceLabels, load_labels, load_pt_labels, raw_to_targets,
                                     save_labels, select_queries, write_pt_labels)
from prefmmt_jax.data.queries import (EpisodeCrossingWarning, crossing_report, episode_bounds,
                                      make_pair_batch, sample_query_pairs)
from prefmmt_jax.data.teacher import scripted_labels, segment_returns

__all__ = [
    "atomic_path", "atomic_write_bytes",
    "check_d4rl_dict", "dones_float", "load_d4rl_hdf5", "qlearning_dataset",
    "split_into_trajectories", "trajectory_bounds", "trajectory_ids", "validate_episodes",
    "write_d4rl_hdf5",
    "PreferenceLabels", "load_labels", "load_pt_labels", "raw_to_targets", "save_labels",
    "select_queries", "write_pt_labels",
    "EpisodeCrossingWarning", "crossing_report", "episode_bounds", "make_pair_batch",
    "sample_query_pairs",
    "scripted_labels", "segment_returns",
]
