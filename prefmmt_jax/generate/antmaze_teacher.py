"""The synthetic AntMaze teacher: a NON-Markovian score of a clip by its progress along the maze's
corridors toward the eval target (see ``prefmmt_jax.generate.antmaze``'s docstring, "Labels")."""
from __future__ import annotations

import dataclasses

import numpy as np

from prefmmt_jax.envs.maze import Maze


@dataclasses.dataclass(frozen=True)
class MazeTeacher:
    reach_bonus: float = 4.0       # reaching the target is worth one cell of progress
    tie_band: float = 0.5          # half a metre along the corridor is not visible
    error_rate: float = 0.05


def path_distance(maze: Maze, xy: np.ndarray, target: np.ndarray) -> np.ndarray:
    """Metres from each xy to ``target`` along the maze: straight line inside the target's cell, else
    BFS cells between the two cells x 4 + the offset from the own cell's centre (unreachable cells
    count as farther than any reachable one)."""
    rows, cols = maze.xy_to_cell(xy[:, 0], xy[:, 1])
    rows = np.clip(rows, 0, maze.n_rows - 1)
    cols = np.clip(cols, 0, maze.n_cols - 1)
    t_row, t_col = (int(v) for v in maze.xy_to_cell(target[0], target[1]))
    cells = maze.distance_table[:, :, t_row, t_col].astype(np.float64)
    big = cells.max() + 2
    cells = np.where(cells < 0, big, cells)
    centre = np.stack(maze.cell_to_xy(rows, cols), axis=1)
    n_cells = cells[rows, cols]
    return np.where(n_cells == 0, np.linalg.norm(xy - target[None], axis=1),
                    n_cells * maze.scaling + np.linalg.norm(xy - centre, axis=1))


def maze_progress_scores(xys: np.ndarray, rewards: np.ndarray, starts: np.ndarray, query_len: int,
                         maze: Maze, target: np.ndarray, teacher: MazeTeacher = MazeTeacher()) -> np.ndarray:
    first = xys[starts]
    last = xys[starts + query_len - 1]
    progress = path_distance(maze, first, target) - path_distance(maze, last, target)
    window = starts[:, None] + np.arange(query_len)[None]
    reached = (rewards[window] > 0).any(axis=1).astype(np.float64)
    return progress + teacher.reach_bonus * reached
