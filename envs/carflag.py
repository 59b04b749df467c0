"""Car-Flag: a 1-D car that must learn from a priest which end of the road is heaven.

The car starts near the middle of the road with zero speed. Heaven lies at one end (a fair coin per
episode) and hell at the other; the side is shown in the observation only while the car is inside
the priest's band 0.3 <= x <= 0.7. Reaching x >= 1 or x <= -1 ends the episode with +1 at heaven's
end and -1 at hell's. Dynamics and constants follow the reference (``extra-car-flag-v0``).
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np

from envs.core import BatchedCore

#: The force applied by each of the 7 actions.
FORCES = np.linspace(-1.0, 1.0, 7)
POWER = 0.0015
MAX_SPEED = 0.07
MAX_POSITION = 1.1
#: The episode ends once |x| reaches this.
GOAL_POSITION = 1.0
#: The priest's band, where the heaven side is shown.
BAND_LOW, BAND_HIGH = 0.3, 0.7
#: The start position is drawn from U(-START_SPREAD, START_SPREAD).
START_SPREAD = 0.2

_LOW = np.array([-MAX_POSITION, -MAX_SPEED, -1.0], dtype=np.float32)
_HIGH = np.array([MAX_POSITION, MAX_SPEED, 1.0], dtype=np.float32)


class CarFlagCore(BatchedCore):
    """N copies of Car-Flag stepped together.

    Observation ``[x, v, direction]`` and state ``[x, v, heaven]`` are float32; the dynamics run in
    float64 (as the reference's do), so the emitted values are roundings of the internal ones. With
    ``belief=True`` the belief is over ``belief_support(state)`` = the state with heaven -1 and +1.
    """

    default_max_steps = 1000

    def __init__(self, num_envs: int, belief: bool = False):
        super().__init__(num_envs, belief)
        self.observation_space = gym.spaces.Box(_LOW, _HIGH, dtype=np.float32)
        self.state_space = gym.spaces.Box(_LOW, _HIGH, dtype=np.float32)
        self.action_space = gym.spaces.Discrete(len(FORCES))
        n = self.num_envs
        self.x = np.zeros(n, dtype=np.float64)
        self.v = np.zeros(n, dtype=np.float64)
        #: +1 when heaven is to the right, -1 when to the left.
        self.heaven = np.ones(n, dtype=np.int64)
        #: Whether the heaven side has appeared in any observation of the current episode.
        self.seen = np.zeros(n, dtype=bool)
        self.obs = np.zeros((n, 3), dtype=np.float32)

    def _observe(self) -> None:
        """Refresh ``obs`` from the state and record whether the direction has now been seen."""
        in_band = (self.x >= BAND_LOW) & (self.x <= BAND_HIGH)
        self.obs[:, 0] = self.x
        self.obs[:, 1] = self.v
        self.obs[:, 2] = np.where(in_band, self.heaven, 0)
        self.seen |= in_band

    def reset(self, mask: np.ndarray, rng: np.random.Generator) -> None:
        """Draw heaven's side, the start position and zero speed for the copies where ``mask``."""
        mask = np.asarray(mask, dtype=bool)
        k = int(mask.sum())
        self.heaven[mask] = 2 * rng.integers(0, 2, size=k) - 1
        self.x[mask] = rng.uniform(-START_SPREAD, START_SPREAD, size=k)
        self.v[mask] = 0.0
        self.seen[mask] = False
        self._observe()

    def step(self, actions: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """Apply the forces of ``actions``; return ``(rewards, terminated)`` (``rng`` is unused)."""
        force = FORCES[np.asarray(actions, dtype=np.int64)]
        self.v = np.clip(self.v + POWER * force, -MAX_SPEED, MAX_SPEED)
        self.x = np.clip(self.x + self.v, -MAX_POSITION, MAX_POSITION)
        # The reference's inelastic left wall: a car pinned there loses its leftward speed.
        self.v[(self.x == -MAX_POSITION) & (self.v < 0)] = 0.0
        terminated = np.abs(self.x) >= GOAL_POSITION
        # The end reached is heaven's exactly when its sign matches the heaven side.
        rewards = np.where(terminated, np.sign(self.x) * self.heaven, 0.0)
        self._observe()
        return rewards, terminated

    def states(self) -> np.ndarray:
        """``[x, v, heaven]`` per copy, float32, shape ``(N, 3)``."""
        return np.stack([self.x, self.v, self.heaven], axis=1).astype(np.float32)

    def beliefs(self) -> np.ndarray:
        """``[P(heaven = -1 | h), P(heaven = +1 | h)]`` per copy, shape ``(N, 2)``."""
        right = np.where(self.seen, (self.heaven > 0).astype(np.float64), 0.5)
        return np.stack([1.0 - right, right], axis=1)

    def belief_support(self, state: np.ndarray) -> np.ndarray:
        """The two states that share ``state``'s position and speed: heaven -1, then heaven +1."""
        state = np.asarray(state, dtype=np.float32)
        support = np.stack([state, state]).astype(np.float32)
        support[:, 2] = [-1.0, 1.0]
        return support

    def reward_bound(self) -> float:
        """1: the only reward is +1 or -1 at the end of the road."""
        return 1.0

    def set_states(self, idx: np.ndarray, states: np.ndarray, elapsed: np.ndarray) -> None:
        """Put copies ``idx`` into ``states`` (``[x, v, heaven]`` rows); the side is then known.

        ``elapsed`` plays no part in Car-Flag's dynamics (the step limit is the wrapper's business).
        """
        idx = np.asarray(idx, dtype=np.int64)
        states = np.asarray(states, dtype=np.float32).reshape(len(idx), 3)
        if not np.isin(states[:, 2], (-1.0, 1.0)).all():
            raise ValueError(f"heaven must be -1 or +1, got {states[:, 2]!r}")
        if ((states < _LOW) | (states > _HIGH)).any():
            raise ValueError(f"states outside {self.state_space}: {states!r}")
        self.x[idx] = states[:, 0]
        self.v[idx] = states[:, 1]
        self.heaven[idx] = states[:, 2].astype(np.int64)
        self._observe()
        # The critic's oracle rollouts start from a known state, so the side counts as known.
        self.seen[idx] = True
