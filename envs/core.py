"""One vectorised simulator core per env family, and the two gymnasium faces built on it.

Every env family implements :class:`BatchedCore`: N copies of the POMDP held as numpy arrays and
stepped together. The single env (:class:`SingleEnv`) is that core with N = 1, and the vector env
(:class:`BatchedEnv`) is the same core with N copies plus same-step autoreset. Because both
faces run the same code, the single and batched envs are statistically identical by
construction; the tests still check it.

Conventions (all envs):
- ``reset -> (obs, info)``, ``step(a) -> (obs, r, terminated, truncated, info)``.
- ``info["state"]`` holds the hidden state of the returned observation. At the terminal step that
  is the state the terminating transition produced: for Car-Flag and Cleaner the episode's last
  state, but for tabular models a post-terminal draw s' ~ T[a][s, .] from the terminating row
  (which for the ``.pomdp`` files and the generators is the start distribution, so s' is a start
  state and the observation is emitted from it), not the state s in which the terminating action
  was taken. :class:`BatchedEnv` reports this same value as ``info["final_state"]``.
  With ``belief=True``, ``info["belief"]`` holds P(s_t | h_t) as a vector of probabilities over
  ``belief_support(state)``, the candidate states.
- ``max_steps`` (None = no limit) sets ``truncated`` (never ``terminated``) when reached.
"""

from __future__ import annotations

import copy
from abc import ABC, abstractmethod
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space


class BatchedCore(ABC):
    """N copies of one POMDP, stepped together in numpy.

    Subclasses set ``observation_space``, ``action_space`` (Discrete) and ``state_space`` for a
    single copy, hold the per-copy arrays themselves, and keep ``self.obs`` (shape
    ``(N, *obs_shape)``) equal to the current observation of every copy.
    """

    observation_space: gym.Space
    action_space: gym.spaces.Discrete
    state_space: gym.Space
    #: The limit applied by default when the family has no natural horizon (None: no limit).
    default_max_steps: int | None = None

    def __init__(self, num_envs: int, belief: bool = False):
        self.num_envs = int(num_envs)
        self.track_belief = bool(belief)
        self.obs: np.ndarray

    @abstractmethod
    def reset(self, mask: np.ndarray, rng: np.random.Generator) -> None:
        """Draw fresh start states (and observations, beliefs) for the copies where ``mask``."""

    @abstractmethod
    def step(self, actions: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """Advance every copy by one step; return ``(rewards float64 (N,), terminated bool
        (N,))``."""

    @abstractmethod
    def states(self) -> np.ndarray:
        """The hidden states, shape ``(N, *state_shape)`` (a copy, safe to keep)."""

    def beliefs(self) -> np.ndarray:
        """P(s_t | h_t) over ``belief_support`` for every copy, shape ``(N, K)``."""
        raise NotImplementedError(f"{type(self).__name__} has no exact belief")

    @abstractmethod
    def belief_support(self, state: np.ndarray) -> np.ndarray:
        """The K candidate states that ``beliefs()`` weights, for a copy in ``state``."""

    def reward_bound(self) -> float | None:
        """The largest |reward| of one step (None: not known), for bounds on values."""
        return None

    @abstractmethod
    def set_states(self, idx: np.ndarray, states: np.ndarray, elapsed: np.ndarray) -> None:
        """Put copies ``idx`` into hidden ``states`` after ``elapsed`` steps (for oracle rollouts).

        The observation becomes the one emitted in that state where that is defined; the belief,
        if tracked, becomes the point mass on the state.
        """

    def clone(self) -> BatchedCore:
        return copy.deepcopy(self)


def _check_actions(core: BatchedCore, actions: Any) -> np.ndarray:
    actions = np.asarray(actions)
    if actions.shape != (core.num_envs,):
        raise ValueError(f"expected {core.num_envs} actions, got shape {actions.shape}")
    n = core.action_space.n
    if actions.dtype.kind not in "iu" or (actions < 0).any() or (actions >= n).any():
        raise ValueError(f"actions must be integers in [0, {n}), got {actions!r}")
    return actions.astype(np.int64)


class SingleEnv(gym.Env):
    """A gymnasium env over a one-copy :class:`BatchedCore`."""

    metadata = {"render_modes": []}

    def __init__(self, core: BatchedCore, max_steps: int | None = None):
        if core.num_envs != 1:
            raise ValueError("SingleEnv needs a one-copy core")
        if max_steps is not None and max_steps < 1:
            raise ValueError(f"max_steps must be a positive integer or None, got {max_steps}")
        self.core = core
        self.max_steps = max_steps
        self.observation_space = core.observation_space
        self.action_space = core.action_space
        self.state_space = core.state_space
        self.elapsed_steps = 0
        self._started = False

    def _info(self) -> dict[str, Any]:
        info: dict[str, Any] = {"state": self.core.states()[0]}
        if self.core.track_belief:
            info["belief"] = self.core.beliefs()[0]
        return info

    def _obs(self) -> Any:
        return self.core.obs[0].copy() if self.core.obs.ndim > 1 else self.core.obs[0].item()

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        self.core.reset(np.ones(1, dtype=bool), self.np_random)
        self.elapsed_steps = 0
        self._started = True
        return self._obs(), self._info()

    def step(self, action):
        if not self._started:
            raise RuntimeError("call reset() before step()")
        if not self.action_space.contains(action):
            raise ValueError(f"action {action!r} is not in {self.action_space}")
        rewards, terminated = self.core.step(np.array([int(action)]), self.np_random)
        self.elapsed_steps += 1
        term = bool(terminated[0])
        trunc = (not term) and self.max_steps is not None and self.elapsed_steps >= self.max_steps
        if term or trunc:
            self._started = False
        return self._obs(), float(rewards[0]), term, trunc, self._info()

    @property
    def state(self) -> np.ndarray:
        """The current hidden state."""
        return self.core.states()[0]

    def set_state(self, state: Any, elapsed_steps: int = 0) -> None:
        """Put the env into hidden ``state`` as if ``elapsed_steps`` steps had passed."""
        self.core.set_states(np.array([0]), np.asarray(state)[None], np.array([elapsed_steps]))
        self.elapsed_steps = int(elapsed_steps)
        self._started = True

    def belief_support(self, state: Any | None = None) -> np.ndarray:
        """The candidate states weighted by ``info["belief"]`` (default: for the current state)."""
        return self.core.belief_support(self.state if state is None else np.asarray(state))

    def clone(self) -> SingleEnv:
        """An independent copy in the same state, with the same random stream."""
        return copy.deepcopy(self)


class BatchedEnv(VectorEnv):
    """``num_envs`` copies stepped at once in numpy, with same-step autoreset.

    When a copy ends (terminated or truncated) it is reset in the same step: the returned
    observation and ``info["state"]`` are the new episode's first ones, and ``info["final_obs"]``,
    ``info["final_state"]`` (and ``info["final_belief"]``) hold the last ones, valid where
    ``info["_final"]`` is True.
    """

    metadata = {"autoreset_mode": AutoresetMode.SAME_STEP, "render_modes": []}

    def __init__(self, core: BatchedCore, max_steps: int | None = None, seed: int | None = None):
        if max_steps is not None and max_steps < 1:
            raise ValueError(f"max_steps must be a positive integer or None, got {max_steps}")
        self.core = core
        self.num_envs = core.num_envs
        self.max_steps = max_steps
        self.single_observation_space = core.observation_space
        self.single_action_space = core.action_space
        self.single_state_space = core.state_space
        self.observation_space = batch_space(core.observation_space, self.num_envs)
        self.action_space = batch_space(core.action_space, self.num_envs)
        self.state_space = batch_space(core.state_space, self.num_envs)
        self.elapsed_steps = np.zeros(self.num_envs, dtype=np.int64)
        self.rng = np.random.default_rng(seed)
        self._started = False

    def _info(self) -> dict[str, Any]:
        info: dict[str, Any] = {"state": self.core.states()}
        if self.core.track_belief:
            info["belief"] = self.core.beliefs()
        return info

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        if seed is not None:
            self.rng = np.random.default_rng(seed)
        self.core.reset(np.ones(self.num_envs, dtype=bool), self.rng)
        self.elapsed_steps[:] = 0
        self._started = True
        return self.core.obs.copy(), self._info()

    def step(self, actions):
        if not self._started:
            raise RuntimeError("call reset() before step()")
        actions = _check_actions(self.core, actions)
        rewards, terminated = self.core.step(actions, self.rng)
        self.elapsed_steps += 1
        truncated = ~terminated
        if self.max_steps is None:
            truncated &= False
        else:
            truncated &= self.elapsed_steps >= self.max_steps
        done = terminated | truncated
        info: dict[str, Any] = {}
        if done.any():
            info["final_obs"] = self.core.obs.copy()
            info["final_state"] = self.core.states()
            if self.core.track_belief:
                info["final_belief"] = self.core.beliefs()
            info["_final"] = done.copy()
            self.core.reset(done, self.rng)
            self.elapsed_steps[done] = 0
        info.update(self._info())
        return self.core.obs.copy(), rewards, terminated, truncated, info

    def set_state(
        self, states: np.ndarray, elapsed_steps: np.ndarray | int = 0, idx: np.ndarray | None = None
    ) -> None:
        """Put copies ``idx`` (default: all) into hidden ``states`` after ``elapsed_steps``
        steps."""
        idx = np.arange(self.num_envs) if idx is None else np.asarray(idx)
        elapsed = np.broadcast_to(np.asarray(elapsed_steps, dtype=np.int64), idx.shape).copy()
        self.core.set_states(idx, np.asarray(states), elapsed)
        self.elapsed_steps[idx] = elapsed
        self._started = True

    def belief_support(self, state: np.ndarray) -> np.ndarray:
        """The candidate states weighted by ``info["belief"]`` for a copy in ``state``."""
        return self.core.belief_support(np.asarray(state))

    def clone(self) -> BatchedEnv:
        """An independent copy in the same state, with the same random stream."""
        return copy.deepcopy(self)
