"""Maze maps, geometry, wall merging and the BFS waypoint planner (numpy + a little jax, no MJX)."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from prefmmt_jax.envs import maze as mz
from prefmmt_jax.errors import PrefMMTInputError

# D4RL's maps as nested lists (1 wall, 0 free, 'r' reset, 'g' goal), typed in independently of the
# strings in maze.py so a typo in either shows up.
R, G = "r", "g"
D4RL_BIG_MAZE = [[1, 1, 1, 1, 1, 1, 1, 1],
                 [1, R, 0, 1, 1, 0, 0, 1],
                 [1, 0, 0, 1, 0, 0, G, 1],
                 [1, 1, 0, 0, 0, 1, 1, 1],
                 [1, 0, 0, 1, 0, 0, 0, 1],
                 [1, G, 1, 0, 0, 1, 0, 1],
                 [1, 0, 0, 0, 1, G, 0, 1],
                 [1, 1, 1, 1, 1, 1, 1, 1]]
D4RL_BIG_MAZE_TEST = [[1, 1, 1, 1, 1, 1, 1, 1],
                      [1, R, 0, 1, 1, 0, 0, 1],
                      [1, 0, 0, 1, 0, 0, 0, 1],
                      [1, 1, 0, 0, 0, 1, 1, 1],
                      [1, 0, 0, 1, 0, 0, 0, 1],
                      [1, 0, 1, 0, 0, 1, 0, 1],
                      [1, 0, 0, 0, 1, 0, G, 1],
                      [1, 1, 1, 1, 1, 1, 1, 1]]
D4RL_HARDEST_MAZE = [[1, 1, 1, 1, 1, 1, 1, 1, 1, 1, 1, 1],
                     [1, R, 0, 0, 0, 1, G, 0, 0, 0, 0, 1],
                     [1, 0, 1, 1, 0, 1, 0, 1, 0, 1, 0, 1],
                     [1, 0, 0, 0, 0, G, 0, 1, 0, 0, G, 1],
                     [1, 0, 1, 1, 1, 1, 0, 1, 1, 1, 0, 1],
                     [1, 0, G, 1, 0, 1, 0, 0, 0, 0, 0, 1],
                     [1, 1, 0, 1, 0, 1, 0, 1, 0, 1, 1, 1],
                     [1, 0, 0, 1, G, 0, G, 1, 0, G, 0, 1],
                     [1, 1, 1, 1, 1, 1, 1, 1, 1, 1, 1, 1]]
D4RL_HARDEST_MAZE_TEST = [[1, 1, 1, 1, 1, 1, 1, 1, 1, 1, 1, 1],
                          [1, R, 0, 0, 0, 1, 0, 0, 0, 0, 0, 1],
                          [1, 0, 1, 1, 0, 1, 0, 1, 0, 1, 0, 1],
                          [1, 0, 0, 0, 0, 0, 0, 1, 0, 0, 0, 1],
                          [1, 0, 1, 1, 1, 1, 0, 1, 1, 1, 0, 1],
                          [1, 0, 0, 1, 0, 1, 0, 0, 0, 0, 0, 1],
                          [1, 1, 0, 1, 0, 1, 0, 1, 0, 1, 1, 1],
                          [1, 0, 0, 1, 0, 0, 0, 1, 0, G, 0, 1],
                          [1, 1, 1, 1, 1, 1, 1, 1, 1, 1, 1, 1]]


def _as_codes(rows):
    return np.array([[str(v).upper() for v in row] for row in rows], dtype="<U1")


@pytest.mark.parametrize("name,expected,shape,n_goals", [
    ("BIG_MAZE", D4RL_BIG_MAZE, (8, 8), 3),
    ("BIG_MAZE_TEST", D4RL_BIG_MAZE_TEST, (8, 8), 1),
    ("HARDEST_MAZE", D4RL_HARDEST_MAZE, (9, 12), 7),
    ("HARDEST_MAZE_TEST", D4RL_HARDEST_MAZE_TEST, (9, 12), 1),
])
def test_maps_match_d4rl(name, expected, shape, n_goals):
    maze = mz.make_maze(name)
    np.testing.assert_array_equal(maze.grid, _as_codes(expected))
    assert maze.grid.shape == shape
    assert maze.reset_cell == (1, 1)
    assert (maze.torso_x, maze.torso_y) == (4.0, 4.0)
    assert len(maze.goal_cells) == n_goals
    # the generation and evaluation maps share walls: only the G marks differ
    gen, ev = mz.maze_pair("medium" if "BIG" in name else "large")
    np.testing.assert_array_equal(gen.wall_mask, ev.wall_mask)


@pytest.mark.parametrize("size,centre", [("medium", (20.0, 20.0)), ("large", (32.0, 24.0))])
def test_eval_goal_centres(size, centre):
    _, ev = mz.maze_pair(size)
    (cell,) = ev.goal_cells
    assert ev.cell_to_xy(*cell) == centre


def test_cell_xy_conversions_follow_d4rl():
    maze = mz.make_maze("BIG_MAZE")
    assert maze.cell_to_xy(1, 1) == (0.0, 0.0)            # the R cell is the origin
    assert maze.cell_to_xy(6, 6) == (20.0, 20.0)          # x = col*4 - 4, y = row*4 - 4
    assert maze.cell_to_xy(2, 5) == (16.0, 4.0)
    # D4RL's floor rule: (int(1 + y/4), int(1 + x/4)), with negatives clamped to 1e-4
    assert tuple(map(int, maze.xy_to_cell_d4rl(0.5, 0.5))) == (1, 1)
    assert tuple(map(int, maze.xy_to_cell_d4rl(3.9, 8.1))) == (3, 1)
    assert tuple(map(int, maze.xy_to_cell_d4rl(-1.0, -1.0))) == (1, 1)
    # the containing-cell rule: a cell spans centre +- 2
    assert tuple(map(int, maze.xy_to_cell(1.9, -1.9))) == (1, 1)
    assert tuple(map(int, maze.xy_to_cell(2.1, 5.9))) == (2, 2)
    arrays = mz.MazeArrays(maze, cell_rule="d4rl")
    got = arrays.cell_of(jnp.asarray([[3.9, 8.1], [0.5, 0.5], [20.0, 20.0]]))
    np.testing.assert_array_equal(np.asarray(got), [[3, 1], [1, 1], [6, 6]])
    np.testing.assert_allclose(np.asarray(arrays.cell_centre(jnp.asarray([6, 6]))), [20.0, 20.0])


@pytest.mark.parametrize("name", ["BIG_MAZE", "HARDEST_MAZE", "U_MAZE"])
def test_merged_walls_cover_exactly_the_wall_cells(name):
    maze = mz.make_maze(name)
    boxes = maze.merged_wall_boxes()
    count = np.zeros(maze.grid.shape, int)
    for box in boxes:
        for r, c in box.cells():
            count[r, c] += 1
    np.testing.assert_array_equal(count, maze.wall_mask.astype(int))  # each wall cell once, no free cell
    assert len(boxes) < len(maze.naive_wall_boxes()) / 2
    # world geometry: the union of box footprints equals the union of D4RL's 4x4 blocks
    for box in boxes:
        (cx, cy, cz), (sx, sy, sz) = maze.box_geometry(box)
        assert (cz, sz) == (1.0, 1.0)
        x0, y0 = maze.cell_to_xy(box.row0, box.col0)
        x1, y1 = maze.cell_to_xy(box.row1, box.col1)
        assert np.isclose(cx - sx, x0 - 2.0) and np.isclose(cx + sx, x1 + 2.0)
        assert np.isclose(cy - sy, y0 - 2.0) and np.isclose(cy + sy, y1 + 2.0)


def test_known_merge_counts():
    assert len(mz.make_maze("BIG_MAZE").merged_wall_boxes()) == 13
    assert len(mz.make_maze("HARDEST_MAZE").merged_wall_boxes()) == 16


@pytest.mark.parametrize("name", ["BIG_MAZE", "HARDEST_MAZE"])
def test_planner_reaches_every_goal_from_every_free_cell(name):
    maze = mz.make_maze(name)
    table = maze.next_cell_table
    dist = maze.distance_table
    for goal in maze.free_cells:
        for start in maze.free_cells:
            cell, steps = start, 0
            while cell != goal:
                nxt = tuple(int(v) for v in table[cell[0], cell[1], goal[0], goal[1]])
                assert abs(nxt[0] - cell[0]) + abs(nxt[1] - cell[1]) == 1, (start, goal, cell, nxt)
                assert maze.is_free(*nxt)
                # each step is along a shortest path
                assert dist[nxt[0], nxt[1], goal[0], goal[1]] == dist[cell[0], cell[1], goal[0], goal[1]] - 1
                cell, steps = nxt, steps + 1
                assert steps <= maze.grid.size
            assert steps == dist[start[0], start[1], goal[0], goal[1]]


def test_planner_hand_checked_path_medium():
    maze = mz.make_maze("BIG_MAZE_TEST")
    # From the R cell (1,1) to the eval goal (6,6): 1,1 -> 1,2 (or 2,1) ... the shortest path has 12 moves
    assert maze.distance_table[1, 1, 6, 6] == 10
    path = [(1, 1)]
    while path[-1] != (6, 6):
        r, c = path[-1]
        path.append(tuple(int(v) for v in maze.next_cell_table[r, c, 6, 6]))
    assert len(path) - 1 == 10
    assert path[0] == (1, 1) and (3, 4) in path and path[-2] in [(5, 6), (6, 5)]


def test_planner_handles_d4rl_wall_cells():
    # D4RL's floor rule can put the robot "in" a wall cell next to free space; the planner still
    # answers with a free neighbour on a shortest route.
    maze = mz.make_maze("BIG_MAZE")
    nxt = maze.bfs_next_cell((0, 1), (6, 6))
    assert nxt == (1, 1)


def test_waypoint_in_jit():
    maze = mz.make_maze("BIG_MAZE_TEST")
    arrays = mz.MazeArrays(maze, cell_rule="nearest")
    goal = jnp.asarray([20.5, 20.5])
    wp = jax.jit(arrays.waypoint)(jnp.asarray([0.0, 0.0]), goal, jnp.asarray([0.3, 0.7]))
    first = tuple(int(v) for v in maze.next_cell_table[1, 1, 6, 6])
    expect = np.asarray(maze.cell_to_xy(*first)) + [0.3, 0.7]
    np.testing.assert_allclose(np.asarray(wp), expect, atol=1e-6)
    # in the goal's neighbourhood the waypoint is the goal itself
    wp = arrays.waypoint(jnp.asarray([16.0, 20.0]), goal, jnp.asarray([0.3, 0.7]))
    np.testing.assert_allclose(np.asarray(wp), np.asarray(goal))


def test_bad_maps_rejected():
    with pytest.raises(PrefMMTInputError, match="R cell"):
        mz.parse_map("1 1 1\n1 0 1\n1 1 1")
    with pytest.raises(PrefMMTInputError, match="same number"):
        mz.parse_map("1 1 1\n1 R\n1 1 1")
    with pytest.raises(PrefMMTInputError, match="cell codes"):
        mz.parse_map("1 1 1\n1 R X\n1 1 1")
    with pytest.raises(PrefMMTInputError, match="maze size"):
        mz.maze_pair("huge")
