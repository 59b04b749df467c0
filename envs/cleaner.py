"""Cleaner: two robots, driven as one agent, clean a fixed 13x13 maze in 200 steps.

Every free cell starts dirty. Each step robot 0 moves and cleans the cell it ends on, then robot 1
does the same; the reward is the number of cells cleaned. Each robot sees only the 3x3 window around
itself. The map is the reference's (``extra-cleaner-v0``), shipped as ``data/cleaner_map.txt``.
"""

from __future__ import annotations

from importlib import resources

import gymnasium as gym
import numpy as np

from envs.core import BatchedCore

#: Steps per episode; the episode's natural end.
HORIZON = 200
START = (1, 1)
#: Row/column change of the per-robot actions 0 up, 1 down, 2 left, 3 right.
MOVES = np.array([[-1, 0], [1, 0], [0, -1], [0, 1]], dtype=np.int64)


def load_map() -> np.ndarray:
    """The maze as a bool array, True at walls, read from the shipped ``cleaner_map.txt``."""
    text = resources.files("envs").joinpath("data", "cleaner_map.txt").read_text()
    rows = text.split()
    if len({len(row) for row in rows}) != 1 or set("".join(rows)) - set("#."):
        raise ValueError("cleaner_map.txt must be a rectangle of '#' and '.'")
    walls = np.array([[ch == "#" for ch in row] for row in rows], dtype=bool)
    # The move and window code indexes neighbours without bounds checks, relying on a walled border.
    if not (walls[0].all() and walls[-1].all() and walls[:, 0].all() and walls[:, -1].all()):
        raise ValueError("cleaner_map.txt must be enclosed by walls")
    return walls


WALLS = load_map()
HEIGHT, WIDTH = WALLS.shape
NUM_CELLS = HEIGHT * WIDTH
_WALLS_FLAT = WALLS.ravel()

# Observation cell codes and their 3-channel patterns (the reference's encoding).
_WALL, _CLEAN, _DIRTY, _MATE, _SELF = range(5)
_PATTERNS = np.array([[0, 0, 0], [1, 1, 1], [0, 1, 0], [0, 0, 1], [1, 0, 0]], dtype=np.float32)
# Flat-index offsets of the 3x3 window's cells, in the flattening order i*3+j.
_WINDOW_OFFSETS = np.repeat(np.arange(-1, 2), 3) * WIDTH + np.tile(np.arange(-1, 2), 3)
_CENTRE = 4
# State channels: clean, wall, dirty, robot 0, robot 1.
_CH_CLEAN, _CH_WALL, _CH_DIRTY, _CH_ROBOT0, _CH_ROBOT1 = range(5)
_NUM_CHANNELS = 5
_GRID_DIMS = NUM_CELLS * _NUM_CHANNELS


class CleanerCore(BatchedCore):
    """N copies of Cleaner stepped together.

    Observation: 54 floats in {0, 1} (robot 0's window, then robot 1's). State: the 13x13x5 one-hot
    grid (845 floats); with ``time_in_state=True`` one more entry, the elapsed fraction t/200, so
    the state is Markov in the time left. The state is a deterministic function of the history, so
    the belief is the point mass on the true state.
    """

    default_max_steps = None

    def __init__(self, num_envs: int, belief: bool = False, time_in_state: bool = False):
        super().__init__(num_envs, belief)
        self.time_in_state = bool(time_in_state)
        self.observation_space = gym.spaces.Box(0.0, 1.0, (2 * 9 * 3,), dtype=np.float32)
        self.state_space = gym.spaces.Box(
            0.0, 1.0, (_GRID_DIMS + int(self.time_in_state),), dtype=np.float32
        )
        self.action_space = gym.spaces.Discrete(len(MOVES) ** 2)
        n = self.num_envs
        self.dirt = np.zeros((n, HEIGHT, WIDTH), dtype=bool)
        #: ``pos[copy, robot] = (row, col)``.
        self.pos = np.zeros((n, 2, 2), dtype=np.int64)
        #: Steps taken in the current episode.
        self.t = np.zeros(n, dtype=np.int64)
        self.obs = np.zeros((n, self.observation_space.shape[0]), dtype=np.float32)

    def _observe(self, idx: np.ndarray) -> None:
        """Refresh ``obs`` of copies ``idx`` (int array) from their robots and dirt."""
        k = len(idx)
        centres = self.pos[idx, :, 0] * WIDTH + self.pos[idx, :, 1]  # (k, robot), flat cell index
        cells = centres[:, :, None] + _WINDOW_OFFSETS  # (k, robot, window cell)
        dirt = self.dirt.reshape(-1, NUM_CELLS)[idx]
        dirty = np.take_along_axis(dirt, cells.reshape(k, -1), axis=1).reshape(cells.shape)
        codes = np.where(_WALLS_FLAT[cells], _WALL, np.where(dirty, _DIRTY, _CLEAN))
        codes[cells == centres[:, ::-1, None]] = _MATE
        codes[:, :, _CENTRE] = _SELF
        # np.take gathers the pattern rows several times faster than fancy indexing does.
        self.obs[idx] = np.take(_PATTERNS, codes, axis=0).reshape(k, -1)

    def reset(self, mask: np.ndarray, rng: np.random.Generator) -> None:
        """Make every free cell dirty and put both robots at the start (``rng`` is unused)."""
        idx = np.flatnonzero(mask)
        self.dirt[idx] = ~WALLS
        self.pos[idx] = START
        self.t[idx] = 0
        self._observe(idx)

    def _move_and_clean(self, robot: int, moves: np.ndarray) -> np.ndarray:
        """Move one robot of every copy (walls block) and clean its cell; return what it cleaned."""
        target = self.pos[:, robot] + MOVES[moves]
        blocked = WALLS[target[:, 0], target[:, 1]]
        self.pos[:, robot] = np.where(blocked[:, None], self.pos[:, robot], target)
        rows, cols = self.pos[:, robot, 0], self.pos[:, robot, 1]
        copies = np.arange(self.num_envs)
        cleaned = self.dirt[copies, rows, cols]
        self.dirt[copies, rows, cols] = False
        return cleaned

    def step(self, actions: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """Apply joint ``actions`` (robot 0 = a // 4, robot 1 = a % 4); episodes end at t = 200."""
        actions = np.asarray(actions, dtype=np.int64)
        # Robot 0 moves and cleans first, so robot 1 finds a cell they share already clean.
        cleaned = self._move_and_clean(0, actions // len(MOVES)).astype(np.float64)
        cleaned += self._move_and_clean(1, actions % len(MOVES))
        self.t += 1
        self._observe(np.arange(self.num_envs))
        return cleaned, self.t >= HORIZON

    def states(self) -> np.ndarray:
        """The one-hot grid (plus t/200 with ``time_in_state``) per copy, float32."""
        n = self.num_envs
        dirt = self.dirt.reshape(n, NUM_CELLS)
        walls = np.broadcast_to(_WALLS_FLAT, dirt.shape)
        no_robot = np.zeros_like(dirt)
        # Channels in state order: clean, wall, dirty, robot 0, robot 1.
        grid = np.stack([~(dirt | walls), walls, dirt, no_robot, no_robot], axis=2)
        centres = self.pos[:, :, 0] * WIDTH + self.pos[:, :, 1]
        copies = np.arange(n)
        grid[copies, centres[:, 0], _CH_ROBOT0] = True
        grid[copies, centres[:, 1], _CH_ROBOT1] = True
        flat = grid.reshape(n, _GRID_DIMS).astype(np.float32)
        if not self.time_in_state:
            return flat
        return np.concatenate([flat, (self.t / HORIZON).astype(np.float32)[:, None]], axis=1)

    def beliefs(self) -> np.ndarray:
        """All mass on the true state: shape ``(N, 1)`` of ones."""
        return np.ones((self.num_envs, 1))

    def belief_support(self, state: np.ndarray) -> np.ndarray:
        """The one candidate state, ``state`` itself, shape ``(1, *state_shape)``."""
        return np.asarray(state, dtype=np.float32)[None]

    def reward_bound(self) -> float:
        """2: each robot cleans at most one cell per step."""
        return 2.0

    def set_states(self, idx: np.ndarray, states: np.ndarray, elapsed: np.ndarray) -> None:
        """Decode robots and dirt of copies ``idx`` from one-hot ``states``, at step ``elapsed``.

        ``elapsed`` sets the step counter (with ``time_in_state`` it takes precedence over the
        state's time entry). Raises ``ValueError`` on a grid that is not a valid Cleaner state.
        """
        idx = np.asarray(idx, dtype=np.int64)
        elapsed = np.asarray(elapsed, dtype=np.int64).reshape(len(idx))
        states = np.asarray(states, dtype=np.float32).reshape(len(idx), -1)
        if states.shape[1] != self.state_space.shape[0]:
            raise ValueError(f"states must have {self.state_space.shape[0]} entries per copy")
        if ((elapsed < 0) | (elapsed >= HORIZON)).any():
            raise ValueError(f"elapsed must lie in [0, {HORIZON}), got {elapsed!r}")
        grid = states[:, :_GRID_DIMS].reshape(len(idx), NUM_CELLS, _NUM_CHANNELS)
        if not np.isin(grid, (0.0, 1.0)).all():
            raise ValueError("state entries must be 0 or 1")
        cell_kinds = grid[:, :, [_CH_CLEAN, _CH_WALL, _CH_DIRTY]]
        if (cell_kinds.sum(axis=2) != 1).any() or (grid[:, :, _CH_WALL] != _WALLS_FLAT).any():
            raise ValueError("each cell must be one of clean, wall, dirty, with walls per the map")
        robots = grid[:, :, [_CH_ROBOT0, _CH_ROBOT1]]
        if (robots.sum(axis=1) != 1).any():
            raise ValueError("each robot channel must mark exactly one cell")
        cells = robots.argmax(axis=1)
        if _WALLS_FLAT[cells].any():
            raise ValueError("robots must stand on free cells")
        self.dirt[idx] = grid[:, :, _CH_DIRTY].reshape(len(idx), HEIGHT, WIDTH) == 1.0
        self.pos[idx] = np.stack([cells // WIDTH, cells % WIDTH], axis=2)
        self.t[idx] = elapsed
        self._observe(idx)
