"""AntMaze maps, geometry and a jit-friendly waypoint planner.

Everything here follows D4RL's ``locomotion/maze_env.py`` conventions (see the project's
``d4rl_facts.md`` section 5):

* maps are row-major grids, row 0 at the top; ``1`` wall, ``0`` free, ``R`` the reset cell (the
  world origin), ``G`` a goal cell;
* each cell is ``SCALING = 4.0`` m square; cell (row, col) has its centre at
  ``x = col * 4 - torso_x``, ``y = row * 4 - torso_y`` where ``(torso_x, torso_y) = 4 * (col_R, row_R)``
  (= (4, 4) in every D4RL map);
* wall blocks are boxes of half-size (2, 2, 1) centred at z = 1.

Two xy -> cell rules exist: ``xy_to_cell_d4rl`` is D4RL's ``_xy_to_rowcol`` (it floors, so it is
offset by half a cell; its planner uses it) and ``xy_to_cell`` is the cell whose square contains
the point. The planner is precomputed with numpy (one BFS per (current, goal) pair, the same search
order as D4RL's ``_get_best_next_rowcol``) into a ``next_cell`` table; inside ``jit`` a waypoint is
a table lookup.
"""
from __future__ import annotations

import dataclasses
import functools
from typing import Dict, List, Sequence, Tuple

import jax.numpy as jnp
import numpy as np

from prefmmt_jax.errors import PrefMMTInputError

SCALING = 4.0        # D4RL maze_size_scaling for every AntMaze task
MAZE_HEIGHT = 0.5    # D4RL maze_height: walls are SCALING * MAZE_HEIGHT = 2 m tall

WALL, FREE, RESET, GOAL = "1", "0", "R", "G"

# --- Maps, verbatim from D4RL (one string per row, cells separated by spaces) -----------------

U_MAZE = """
1 1 1 1 1
1 R 0 0 1
1 1 1 0 1
1 G 0 0 1
1 1 1 1 1
"""

# Generation maps (the datasets): hand-picked G cells.
BIG_MAZE = """
1 1 1 1 1 1 1 1
1 R 0 1 1 0 0 1
1 0 0 1 0 0 G 1
1 1 0 0 0 1 1 1
1 0 0 1 0 0 0 1
1 G 1 0 0 1 0 1
1 0 0 0 1 G 0 1
1 1 1 1 1 1 1 1
"""

HARDEST_MAZE = """
1 1 1 1 1 1 1 1 1 1 1 1
1 R 0 0 0 1 G 0 0 0 0 1
1 0 1 1 0 1 0 1 0 1 0 1
1 0 0 0 0 G 0 1 0 0 G 1
1 0 1 1 1 1 0 1 1 1 0 1
1 0 G 1 0 1 0 0 0 0 0 1
1 1 0 1 0 1 0 1 0 1 1 1
1 0 0 1 G 0 G 1 0 G 0 1
1 1 1 1 1 1 1 1 1 1 1 1
"""

# Evaluation maps of antmaze-{medium,large}-*-v2 (one G cell: the evaluation goal).
BIG_MAZE_TEST = """
1 1 1 1 1 1 1 1
1 R 0 1 1 0 0 1
1 0 0 1 0 0 0 1
1 1 0 0 0 1 1 1
1 0 0 1 0 0 0 1
1 0 1 0 0 1 0 1
1 0 0 0 1 0 G 1
1 1 1 1 1 1 1 1
"""

HARDEST_MAZE_TEST = """
1 1 1 1 1 1 1 1 1 1 1 1
1 R 0 0 0 1 0 0 0 0 0 1
1 0 1 1 0 1 0 1 0 1 0 1
1 0 0 0 0 0 0 1 0 0 0 1
1 0 1 1 1 1 0 1 1 1 0 1
1 0 0 1 0 1 0 0 0 0 0 1
1 1 0 1 0 1 0 1 0 1 1 1
1 0 0 1 0 0 0 1 0 G 0 1
1 1 1 1 1 1 1 1 1 1 1 1
"""

MAPS: Dict[str, str] = {
    "U_MAZE": U_MAZE, "BIG_MAZE": BIG_MAZE, "HARDEST_MAZE": HARDEST_MAZE,
    "U_MAZE_TEST": U_MAZE, "BIG_MAZE_TEST": BIG_MAZE_TEST, "HARDEST_MAZE_TEST": HARDEST_MAZE_TEST,
}
# task size -> (generation map, evaluation map)
MAZE_MAPS: Dict[str, Tuple[str, str]] = {
    "umaze": ("U_MAZE", "U_MAZE_TEST"),
    "medium": ("BIG_MAZE", "BIG_MAZE_TEST"),
    "large": ("HARDEST_MAZE", "HARDEST_MAZE_TEST"),
}


def parse_map(text: str) -> np.ndarray:
    """A map string -> [rows, cols] array of single-character cell codes."""
    rows = [line.split() for line in text.strip().splitlines() if line.strip()]
    if not rows or any(len(r) != len(rows[0]) for r in rows):
        raise PrefMMTInputError("maze rows must all have the same number of cells", field="maze_map")
    grid = np.array(rows, dtype="<U1")
    bad = set(np.unique(grid)) - {WALL, FREE, RESET, GOAL}
    if bad:
        raise PrefMMTInputError(f"unknown maze cell codes {sorted(bad)}", field="maze_map",
                                expected="'1', '0', 'R' or 'G'")
    if int((grid == RESET).sum()) != 1:
        raise PrefMMTInputError("a maze needs exactly one R cell", field="maze_map")
    return grid


@dataclasses.dataclass(frozen=True)
class WallBox:
    """An axis-aligned wall box covering cells rows [row0, row1] x cols [col0, col1] (inclusive)."""

    row0: int
    col0: int
    row1: int
    col1: int

    def cells(self) -> List[Tuple[int, int]]:
        return [(r, c) for r in range(self.row0, self.row1 + 1) for c in range(self.col0, self.col1 + 1)]


class Maze:
    """One maze grid with D4RL's geometry."""

    def __init__(self, grid: np.ndarray | str, scaling: float = SCALING, name: str = "maze"):
        self.grid = parse_map(grid) if isinstance(grid, str) else np.asarray(grid, dtype="<U1")
        self.name = name
        self.scaling = float(scaling)
        self.n_rows, self.n_cols = self.grid.shape
        (r_row,), (r_col,) = np.nonzero(self.grid == RESET)
        self.reset_cell = (int(r_row), int(r_col))
        # D4RL `_find_robot`: (torso_x, torso_y) = (col_R * scaling, row_R * scaling)
        self.torso_x = r_col * self.scaling
        self.torso_y = r_row * self.scaling
        self.wall_mask = self.grid == WALL
        self.free_mask = ~self.wall_mask
        self.free_cells = [tuple(map(int, rc)) for rc in np.argwhere(self.free_mask)]
        self.goal_cells = [tuple(map(int, rc)) for rc in np.argwhere(self.grid == GOAL)]

    # -- geometry -------------------------------------------------------------------------------
    def cell_to_xy(self, row, col):
        """Centre of cell (row, col): D4RL's ``_rowcol_to_xy`` without noise. Works on arrays."""
        return col * self.scaling - self.torso_x, row * self.scaling - self.torso_y

    def xy_to_cell_d4rl(self, x, y):
        """D4RL's ``_xy_to_rowcol``: ``(int(1 + max(y,1e-4)/4), int(1 + max(x,1e-4)/4))`` (numpy).

        Only equal to the containing cell for points in the upper half of a cell; kept because
        D4RL's data-collection planner used it.
        """
        x = np.maximum(np.asarray(x, dtype=np.float64), 1e-4)
        y = np.maximum(np.asarray(y, dtype=np.float64), 1e-4)
        return (1 + y / self.scaling).astype(np.int64), (1 + x / self.scaling).astype(np.int64)

    def xy_to_cell(self, x, y):
        """The cell whose square contains (x, y) (numpy; nearest centre)."""
        col = np.floor((np.asarray(x) + self.torso_x) / self.scaling + 0.5).astype(np.int64)
        row = np.floor((np.asarray(y) + self.torso_y) / self.scaling + 0.5).astype(np.int64)
        return row, col

    def is_free(self, row: int, col: int) -> bool:
        return 0 <= row < self.n_rows and 0 <= col < self.n_cols and bool(self.free_mask[row, col])

    # -- walls ----------------------------------------------------------------------------------
    def naive_wall_boxes(self) -> List[WallBox]:
        """One box per wall cell (what D4RL builds)."""
        return [WallBox(r, c, r, c) for r, c in np.argwhere(self.wall_mask)]

    def merged_wall_boxes(self) -> List[WallBox]:
        """Greedy merge of wall cells into rectangles that cover every wall cell exactly once.

        Scanning cells in order, each uncovered wall cell starts a box that grows along the scan
        axis as far as uncovered walls go, then across while the whole span is uncovered wall.
        Both scan orders (rows first, columns first) are tried and the one with fewer boxes kept.
        """
        by_rows = _greedy_rectangles(self.wall_mask)
        by_cols = [WallBox(b.col0, b.row0, b.col1, b.row1) for b in _greedy_rectangles(self.wall_mask.T)]
        return by_rows if len(by_rows) <= len(by_cols) else by_cols

    def box_geometry(self, box: WallBox) -> Tuple[Tuple[float, float, float], Tuple[float, float, float]]:
        """(centre xyz, half-size xyz) of a wall box in world coordinates."""
        x0, y0 = self.cell_to_xy(box.row0, box.col0)
        x1, y1 = self.cell_to_xy(box.row1, box.col1)
        half = 0.5 * self.scaling
        height = MAZE_HEIGHT / 2 * self.scaling
        centre = ((x0 + x1) / 2, (y0 + y1) / 2, height)
        size = ((x1 - x0) / 2 + half, (y1 - y0) / 2 + half, height)
        return centre, size

    # -- planner --------------------------------------------------------------------------------
    def bfs_next_cell(self, current: Tuple[int, int], target: Tuple[int, int]) -> Tuple[int, int] | None:
        """Next cell on a shortest path from ``current`` to ``target`` (D4RL's search order).

        Breadth-first from the target over free cells, neighbours visited left, right, down, up;
        the first frontier cell that has ``current`` as a neighbour is the answer (``current``
        may itself be a wall cell, as D4RL's floor rule can place the robot in one). None when no
        path exists.
        """
        if current == target:
            return target
        visited = set()
        frontier = [target]
        while frontier:
            nxt_frontier = []
            for cell in frontier:
                visited.add(cell)
                r, c = cell
                for nb in ((r, c - 1), (r, c + 1), (r + 1, c), (r - 1, c)):
                    if nb == current:
                        return cell
                    if not self.is_free(*nb) or nb in visited:
                        continue
                    nxt_frontier.append(nb)
            # D4RL marks cells visited on expansion; dropping duplicates keeps its order and result
            frontier = list(dict.fromkeys(nxt_frontier))
        return None

    @functools.cached_property
    def next_cell_table(self) -> np.ndarray:
        """int32 [rows, cols, rows, cols, 2]: the next cell from (r, c) toward goal (gr, gc).

        Entries for unreachable pairs (and wall goals) hold the goal itself, so a lookup always
        steers somewhere sensible.
        """
        table = np.zeros((self.n_rows, self.n_cols, self.n_rows, self.n_cols, 2), np.int32)
        table[..., 0] = np.arange(self.n_rows)[None, None, :, None]
        table[..., 1] = np.arange(self.n_cols)[None, None, None, :]
        for goal in self.free_cells:
            for r in range(self.n_rows):
                for c in range(self.n_cols):
                    nxt = self.bfs_next_cell((r, c), goal)
                    if nxt is not None:
                        table[r, c, goal[0], goal[1]] = nxt
        return table

    @functools.cached_property
    def distance_table(self) -> np.ndarray:
        """int32 [rows, cols, rows, cols]: shortest path length in cells between free cells (-1 if none)."""
        dist = -np.ones((self.n_rows, self.n_cols, self.n_rows, self.n_cols), np.int32)
        for goal in self.free_cells:
            d = dist[:, :, goal[0], goal[1]]
            d[goal] = 0
            frontier = [goal]
            while frontier:
                nxt = []
                for r, c in frontier:
                    for nb in ((r, c - 1), (r, c + 1), (r + 1, c), (r - 1, c)):
                        if self.is_free(*nb) and d[nb] < 0:
                            d[nb] = d[r, c] + 1
                            nxt.append(nb)
                frontier = nxt
        return dist



def _greedy_rectangles(mask: np.ndarray) -> List[WallBox]:
    covered = np.zeros_like(mask)
    boxes: List[WallBox] = []
    n_rows, n_cols = mask.shape
    for r in range(n_rows):
        for c in range(n_cols):
            if not mask[r, c] or covered[r, c]:
                continue
            c1 = c
            while c1 + 1 < n_cols and mask[r, c1 + 1] and not covered[r, c1 + 1]:
                c1 += 1
            r1 = r
            while r1 + 1 < n_rows and mask[r1 + 1, c:c1 + 1].all() and not covered[r1 + 1, c:c1 + 1].any():
                r1 += 1
            covered[r:r1 + 1, c:c1 + 1] = True
            boxes.append(WallBox(r, c, r1, c1))
    return boxes


def make_maze(name: str) -> Maze:
    """A maze by map name (``BIG_MAZE``, ``HARDEST_MAZE_TEST``, ...)."""
    if name not in MAPS:
        raise PrefMMTInputError(f"unknown maze map {name!r}", field="maze_map", expected=f"one of {sorted(MAPS)}")
    return Maze(MAPS[name], name=name)


def maze_pair(size: str) -> Tuple[Maze, Maze]:
    """(generation maze, evaluation maze) for ``umaze`` / ``medium`` / ``large``."""
    if size not in MAZE_MAPS:
        raise PrefMMTInputError(f"unknown maze size {size!r}", field="maze", expected=f"one of {sorted(MAZE_MAPS)}")
    gen, ev = MAZE_MAPS[size]
    return make_maze(gen), make_maze(ev)


# --- jit-side helpers -----------------------------------------------------------------------------

class MazeArrays:
    """The maze as device arrays for use inside jit (built once per maze)."""

    def __init__(self, maze: Maze, cell_rule: str = "d4rl"):
        if cell_rule not in ("d4rl", "nearest"):
            raise PrefMMTInputError(f"unknown cell rule {cell_rule!r}", field="cell_rule",
                                    expected="'d4rl' or 'nearest'")
        self.maze = maze
        self.cell_rule = cell_rule
        self.next_cell = jnp.asarray(maze.next_cell_table)
        self.free = jnp.asarray(maze.free_mask)
        self.scaling = maze.scaling
        self.torso = jnp.asarray([maze.torso_x, maze.torso_y], jnp.float32)

    def cell_of(self, xy: jnp.ndarray) -> jnp.ndarray:
        """int32 [.., 2] (row, col) of xy [.., 2], by this object's rule, clipped into the grid."""
        if self.cell_rule == "d4rl":
            p = jnp.maximum(xy, 1e-4)
            row = jnp.floor(1.0 + p[..., 1] / self.scaling)
            col = jnp.floor(1.0 + p[..., 0] / self.scaling)
        else:
            row = jnp.floor((xy[..., 1] + self.torso[1]) / self.scaling + 0.5)
            col = jnp.floor((xy[..., 0] + self.torso[0]) / self.scaling + 0.5)
        row = jnp.clip(row, 0, self.maze.n_rows - 1).astype(jnp.int32)
        col = jnp.clip(col, 0, self.maze.n_cols - 1).astype(jnp.int32)
        return jnp.stack([row, col], axis=-1)

    def cell_centre(self, cell: jnp.ndarray) -> jnp.ndarray:
        """float32 [.., 2] xy centre of (row, col) cells."""
        cell = cell.astype(jnp.float32)
        return jnp.stack([cell[..., 1] * self.scaling - self.torso[0],
                          cell[..., 0] * self.scaling - self.torso[1]], axis=-1)

    def waypoint(self, xy: jnp.ndarray, goal_xy: jnp.ndarray, noise: jnp.ndarray) -> jnp.ndarray:
        """D4RL's navigation waypoint for one robot: the goal itself once the planner's next cell
        is the goal's cell, else the next cell's centre + ``noise`` (D4RL: U(0, 1) per axis)."""
        cur = self.cell_of(xy)
        goal_cell = self.cell_of(goal_xy)
        nxt = self.next_cell[cur[0], cur[1], goal_cell[0], goal_cell[1]]
        at_goal_cell = jnp.all(nxt == goal_cell)
        return jnp.where(at_goal_cell, goal_xy, self.cell_centre(nxt) + noise)


def cells_to_array(cells: Sequence[Tuple[int, int]]) -> np.ndarray:
    return np.asarray(cells, dtype=np.int32).reshape(-1, 2)


__all__ = ["SCALING", "MAZE_HEIGHT", "MAPS", "MAZE_MAPS", "Maze", "WallBox", "MazeArrays", "make_maze",
           "maze_pair", "parse_map", "cells_to_array"]
