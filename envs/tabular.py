"""Compact tabular POMDPs and the vectorised simulator core that runs them.

Representation of a :class:`TabularModel` with S states, A actions and O observations (sized for
Shopping-6, S=1296, A=6, O=72, where a dense R[a, s, s', o] would hold 725M floats and a dense
T[a, s, s'] 10M):

- ``T``: one ``scipy.sparse.csr_matrix`` of shape (S, S) per action, ``T[a][s, s'] = P(s' | s, a)``.
  Sampling and the belief filter use precomputed stacked forms of the same matrices.
- ``O``: a dense (A, S, O) array, ``O[a, s', o] = P(o | a, s')``.
- ``R``: a :class:`RewardTable`: a dense (A, S, O) table of rewards that do not depend on s', plus
  sparse rows over o for the (a, s, s') triples whose reward does depend on s'.
- ``start``: (S,) start distribution; ``reset``: (A, S) bool, ``reset[a, s]`` means taking a in s
  ends the episode (episodic mode of Baisero's ``reset`` extension; the row ``T[a][s]`` says where
  the state goes, which for the ``.pomdp`` files is the start distribution).

Models are immutable (their arrays are read-only), so copies of a core share one model.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import gymnasium as gym
import numpy as np
import scipy.sparse as sp

from envs.core import BatchedCore

#: Tolerance on the sums of probability rows (T rows, O rows, start). It stays this tight: a model
#: built in code sums to 1 up to float rounding, so a larger error is a bug. Only the ``.pomdp``
#: reader accepts the looser sums of probabilities printed to six decimals, and it renormalises
#: them before they reach the model (``envs.pomdp_file.ROUNDING_TOL``).
ROW_SUM_TOL = 1e-6
#: The largest dense reward table ``RewardTable.dense`` agrees to build (entries).
MAX_DENSE_REWARD_ENTRIES = 2**26


def _readonly(array: np.ndarray) -> np.ndarray:
    array.flags.writeable = False
    return array


def _label(names: Sequence[str] | None, index: int) -> str:
    return repr(names[index]) if names is not None else str(index)


def _sampling_keys(row_of_entry: np.ndarray, cdf: np.ndarray) -> np.ndarray:
    """Keys ``row + cdf`` over many probability rows laid end to end.

    ``cdf`` is each entry's within-row cumulative probability divided by the row total, so a
    row's last nonzero entry has exactly 1 and the keys increase across rows: one
    ``searchsorted`` then samples any mix of rows.
    """
    return row_of_entry.astype(np.float64) + cdf


def _sample_rows(keys: np.ndarray, rows: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Positions in ``keys`` (see :func:`_sampling_keys`) drawn for each row in ``rows``."""
    base = rows.astype(np.float64)
    # r + u can round up to r + 1 for u close to 1, which would land in the next row.
    targets = np.minimum(base + rng.random(rows.shape[0]), np.nextafter(base + 1.0, base))
    return np.searchsorted(keys, targets, side="right")


class RewardTable:
    """R[a, s, s', o], stored as a dense part that ignores s' plus sparse s'-specific rows.

    ``base[a, s, o]`` is the reward of (a, s, s', o) for every s' without an override;
    ``overrides`` maps (a, s, s') to the full row over o for that triple. Rewards that depend only
    on (a, s) (all benchmark files) or on (a, s, o) need no override at all.
    """

    def __init__(
        self, base: np.ndarray, overrides: Mapping[tuple[int, int, int], Any] | None = None
    ):
        base = np.array(base, dtype=np.float64)
        if base.ndim != 3:
            raise ValueError(f"reward base must have shape (A, S, O), got {base.shape}")
        self.num_actions, self.num_states, self.num_observations = base.shape
        A, S, O = base.shape
        keys, rows = [], []
        for (a, s, s_next), row in (overrides or {}).items():
            if not (0 <= a < A and 0 <= s < S and 0 <= s_next < S):
                raise ValueError(f"reward override key {(a, s, s_next)} is out of range")
            row = np.broadcast_to(np.asarray(row, dtype=np.float64), (O,))
            # An override equal to its base row changes nothing; dropping it keeps the table small.
            if not np.array_equal(row, base[a, s]):
                keys.append((a * S + s) * S + s_next)
                rows.append(row)
        order = np.argsort(keys, kind="stable")
        self.base = _readonly(base)
        self.override_keys = _readonly(np.asarray(keys, dtype=np.int64)[order])
        self.override_values = _readonly(
            np.asarray(rows, dtype=np.float64).reshape(len(rows), O)[order]
        )

    @classmethod
    def from_dense(cls, rewards: np.ndarray) -> RewardTable:
        """Compress a dense (A, S, S, O) reward array (for small models)."""
        rewards = np.asarray(rewards, dtype=np.float64)
        if rewards.ndim != 4 or rewards.shape[1] != rewards.shape[2]:
            raise ValueError(f"dense rewards must have shape (A, S, S, O), got {rewards.shape}")
        base = rewards[:, :, 0, :]
        differs = (rewards != base[:, :, None, :]).any(axis=-1)
        overrides = {
            (int(a), int(s), int(t)): rewards[a, s, t] for a, s, t in zip(*differs.nonzero())
        }
        return cls(base, overrides)

    @property
    def num_overrides(self) -> int:
        """How many (a, s, s') triples have an s'-specific reward row."""
        return int(self.override_keys.size)

    def lookup(
        self,
        actions: np.ndarray,
        states: np.ndarray,
        next_states: np.ndarray,
        observations: np.ndarray,
    ) -> np.ndarray:
        """R[a, s, s', o] for arrays of equal shape (vectorised)."""
        a, s, t, o = (
            np.asarray(x, dtype=np.int64) for x in (actions, states, next_states, observations)
        )
        out = self.base[a, s, o]
        if self.override_keys.size:
            key = (a * self.num_states + s) * self.num_states + t
            pos = np.minimum(np.searchsorted(self.override_keys, key), self.override_keys.size - 1)
            hit = self.override_keys[pos] == key
            out = np.where(hit, self.override_values[pos, o], out)
        return out

    def dense(self) -> np.ndarray:
        """The full (A, S, S, O) array; refused above ``MAX_DENSE_REWARD_ENTRIES`` entries."""
        A, S, O = self.base.shape
        if A * S * S * O > MAX_DENSE_REWARD_ENTRIES:
            raise ValueError(f"a dense reward table of {A}x{S}x{S}x{O} entries is too large")
        out = np.repeat(self.base[:, :, None, :], S, axis=2)
        a_s, t = np.divmod(self.override_keys, S)
        a, s = np.divmod(a_s, S)
        out[a, s, t] = self.override_values
        return out

    def distinct_values(self) -> np.ndarray:
        """The sorted distinct rewards that some (a, s, s', o) takes."""
        S = self.num_states
        blocks, counts = np.unique(self.override_keys // S, return_counts=True)
        used = np.ones((self.num_actions, self.num_states), dtype=bool)
        # A base row is unused only when every s' of its (a, s) block is overridden.
        full = blocks[counts == S]
        used.reshape(-1)[full] = False
        return np.unique(np.concatenate([self.base[used].ravel(), self.override_values.ravel()]))

    def _rows(self, a: int, s: int, next_states: np.ndarray) -> np.ndarray:
        """R[a, s, t, :] for each t in ``next_states``, shape (len, O)."""
        t, o = np.meshgrid(next_states, np.arange(self.num_observations), indexing="ij")
        return self.lookup(np.full(t.shape, a), np.full(t.shape, s), t, o)

    def differences(
        self,
        other: RewardTable,
        atol: float = 1e-9,
        action_names: Sequence[str] | None = None,
        state_names: Sequence[str] | None = None,
    ) -> list[str]:
        """Where the two tables differ by more than ``atol`` in any entry (empty: they agree).

        Within one (a, s) block every s' without an override (in either table) has the same row,
        so comparing the overridden s' plus one other s' covers all S x O entries.
        """
        if self.base.shape != other.base.shape:
            return [f"reward tables have shapes {self.base.shape} and {other.base.shape}"]
        S = self.num_states
        blocks = np.union1d(self.override_keys // S, other.override_keys // S)
        plain = np.ones(self.num_actions * S, dtype=bool)
        plain[blocks] = False
        plain = plain.reshape(self.num_actions, S)
        found: list[str] = []
        bad = plain & (np.abs(self.base - other.base) > atol).any(axis=-1)
        for a, s in zip(*bad.nonzero()):
            found.append(
                f"R[action {_label(action_names, a)}, state {_label(state_names, s)}]: "
                f"{self.base[a, s].tolist()} != {other.base[a, s].tolist()}"
            )

        def block_keys(keys: np.ndarray, lo: int, hi: int) -> np.ndarray:
            return keys[np.searchsorted(keys, lo) : np.searchsorted(keys, hi)]

        for block in blocks:
            a, s = divmod(int(block), S)
            lo, hi = block * S, (block + 1) * S
            overridden = (
                np.union1d(
                    block_keys(self.override_keys, lo, hi), block_keys(other.override_keys, lo, hi)
                )
                - lo
            )
            free = np.setdiff1d(np.arange(min(S, overridden.size + 1)), overridden)[:1]
            checked = np.concatenate([overridden, free])
            mine, theirs = self._rows(a, s, checked), other._rows(a, s, checked)
            for t in checked[(np.abs(mine - theirs) > atol).any(axis=-1)]:
                found.append(
                    f"R[action {_label(action_names, a)}, state {_label(state_names, s)}, "
                    f"next state {_label(state_names, int(t))}] differs"
                )
        return found


class TabularModel:
    """A tabular POMDP stored compactly (see the module docstring for the representation).

    ``transitions`` is a sequence of A (S, S) matrices (sparse or dense) or a dense (A, S, S)
    array; ``observations`` a dense (A, S, O) array; ``rewards`` a :class:`RewardTable` or a
    dense (A, S, S, O) array; ``start`` the (S,) start distribution; ``reset`` an (A, S) bool
    array (None: no action ends the episode). ``discount`` is informational only.
    """

    def __init__(
        self,
        transitions: Sequence[Any] | np.ndarray,
        observations: np.ndarray,
        rewards: RewardTable | np.ndarray,
        start: np.ndarray,
        reset: np.ndarray | None = None,
        *,
        state_names: Sequence[str] | None = None,
        action_names: Sequence[str] | None = None,
        observation_names: Sequence[str] | None = None,
        discount: float | None = None,
    ):
        O = np.array(observations, dtype=np.float64)
        if O.ndim != 3:
            raise ValueError(f"observations must have shape (A, S, O), got {O.shape}")
        A, S, num_obs = O.shape
        if len(transitions) != A:
            raise ValueError(
                f"expected {A} transition matrices (one per action), got {len(transitions)}"
            )
        self.num_states, self.num_actions, self.num_observations = S, A, num_obs
        self.state_names = self._names(state_names, S, "state")
        self.action_names = self._names(action_names, A, "action")
        self.observation_names = self._names(observation_names, num_obs, "observation")
        self.discount = None if discount is None else float(discount)

        T = []
        for a, matrix in enumerate(transitions):
            m = sp.csr_matrix(matrix, dtype=np.float64, copy=True)
            if m.shape != (S, S):
                raise ValueError(
                    f"transition matrix of action {self._a(a)} has shape {m.shape}, "
                    f"expected {(S, S)}"
                )
            m.eliminate_zeros()
            m.sort_indices()
            if (m.data < 0).any():
                raise ValueError(f"transition matrix of action {self._a(a)} has negative entries")
            sums = np.asarray(m.sum(axis=1)).ravel()
            bad = np.flatnonzero(np.abs(sums - 1.0) > ROW_SUM_TOL)
            if bad.size:
                raise ValueError(
                    f"row of T for action {self._a(a)} state {self._s(bad[0])} sums "
                    f"to {sums[bad[0]]:.9g}, not 1"
                )
            for array in (m.data, m.indices, m.indptr):
                _readonly(array)
            T.append(m)
        self.T: tuple[sp.csr_matrix, ...] = tuple(T)

        if (O < 0).any():
            raise ValueError("observation probabilities must be nonnegative")
        sums = O.sum(axis=-1)
        bad = np.argwhere(np.abs(sums - 1.0) > ROW_SUM_TOL)
        if bad.size:
            a, s = bad[0]
            raise ValueError(
                f"row of O for action {self._a(a)} next state {self._s(s)} sums to "
                f"{sums[a, s]:.9g}, not 1"
            )
        self.O = _readonly(O)

        if not isinstance(rewards, RewardTable):
            rewards = RewardTable.from_dense(rewards)
        if rewards.base.shape != (A, S, num_obs):
            raise ValueError(
                f"reward table is for shape {rewards.base.shape}, expected {(A, S, num_obs)}"
            )
        self.R = rewards

        start = np.array(start, dtype=np.float64)
        if start.shape != (S,) or (start < 0).any() or abs(start.sum() - 1.0) > ROW_SUM_TOL:
            raise ValueError(f"start must be a probability vector over {S} states")
        self.start = _readonly(start)
        reset = np.zeros((A, S), dtype=bool) if reset is None else np.array(reset, dtype=bool)
        if reset.shape != (A, S):
            raise ValueError(f"reset must have shape {(A, S)}, got {reset.shape}")
        self.reset = _readonly(reset)
        self._prepare_sampling()

    @staticmethod
    def _names(names: Sequence[str] | None, n: int, what: str) -> list[str] | None:
        if names is None:
            return None
        names = [str(x) for x in names]
        if len(names) != n:
            raise ValueError(f"expected {n} {what} names, got {len(names)}")
        return names

    def _a(self, a: int) -> str:
        return _label(self.action_names, int(a))

    def _s(self, s: int) -> str:
        return _label(self.state_names, int(s))

    def _prepare_sampling(self) -> None:
        S, A = self.num_states, self.num_actions
        stacked = sp.vstack(self.T, format="csr")
        row_of_entry = np.repeat(np.arange(A * S), np.diff(stacked.indptr))
        # Within-row cumulative sums from one global cumsum: its rounding (about 1e-16 times
        # A * S) is far below any probability that matters, and no Python loop runs over rows.
        cumulative = np.cumsum(stacked.data)
        before_row = np.concatenate([[0.0], cumulative])[stacked.indptr[:-1]]
        within = cumulative - before_row[row_of_entry]
        within /= within[stacked.indptr[1:] - 1][row_of_entry]
        self._t_keys = _readonly(_sampling_keys(row_of_entry, within))
        self._t_next = _readonly(stacked.indices.astype(np.int64))
        # The Bayes filter multiplies beliefs by T[a] from the left; CSR of the transpose makes
        # that one sparse-times-dense product per action.
        self._t_transposed = tuple(m.T.tocsr() for m in self.T)

        cdf = np.cumsum(self.O, axis=-1)
        cdf /= cdf[..., -1:]
        self._o_keys = _readonly(
            _sampling_keys(np.repeat(np.arange(A * S), self.num_observations), cdf.reshape(-1))
        )
        start_cdf = np.cumsum(self.start)
        self._start_cdf = _readonly(start_cdf / start_cdf[-1])

    def __deepcopy__(self, memo: dict) -> TabularModel:
        return self

    # --- single-entry accessors -------------------------------------------------------------

    def transition(self, s: int, a: int) -> np.ndarray:
        """P(s' | s, a) as a dense (S,) vector."""
        return self.T[a][s].toarray().ravel()

    def observation(self, a: int, s_next: int) -> np.ndarray:
        """P(o | a, s') as a dense (O,) vector."""
        return self.O[a, s_next].copy()

    def reward(self, s: int, a: int, s_next: int, o: int) -> float:
        """R[a, s, s', o]."""
        return float(self.R.lookup(*(np.array([x]) for x in (a, s, s_next, o)))[0])

    def terminal(self, s: int, a: int) -> bool:
        """Whether taking ``a`` in ``s`` ends the episode."""
        return bool(self.reset[a, s])

    def belief_update(
        self, belief: np.ndarray, a: int, o: int, continued: bool = True
    ) -> np.ndarray:
        """Bayes filter: b'(s') proportional to O[a, s', o] * sum_s b(s) c(s) T[a][s, s'].

        ``continued=True`` (the episode goes on after ``a``) conditions on that: c(s) = 0 where
        (s, a) ends the episode, 1 elsewhere; ``continued=False`` gives c = 1 (the plain filter).
        """
        return self.belief_update_batch(
            np.asarray(belief, dtype=np.float64)[None],
            np.array([a]),
            np.array([o]),
            np.array([continued]),
        )[0]

    # --- vectorised batch methods (arrays over copies) ----------------------------------------

    def sample_start(self, n: int, rng: np.random.Generator) -> np.ndarray:
        """``n`` start states, int64."""
        return np.searchsorted(self._start_cdf, rng.random(n), side="right").astype(np.int64)

    def sample_next(
        self, states: np.ndarray, actions: np.ndarray, rng: np.random.Generator
    ) -> np.ndarray:
        """s' ~ T[a][s, .] for every copy."""
        rows = np.asarray(actions, dtype=np.int64) * self.num_states + np.asarray(
            states, dtype=np.int64
        )
        return self._t_next[_sample_rows(self._t_keys, rows, rng)]

    def sample_obs(
        self, actions: np.ndarray, next_states: np.ndarray, rng: np.random.Generator
    ) -> np.ndarray:
        """o ~ O[a, s', .] for every copy."""
        rows = np.asarray(actions, dtype=np.int64) * self.num_states + np.asarray(
            next_states, dtype=np.int64
        )
        return _sample_rows(self._o_keys, rows, rng) - rows * self.num_observations

    def rewards(
        self,
        states: np.ndarray,
        actions: np.ndarray,
        next_states: np.ndarray,
        observations: np.ndarray,
    ) -> np.ndarray:
        """R[a, s, s', o] for every copy, float64."""
        return self.R.lookup(actions, states, next_states, observations)

    def terminals(self, states: np.ndarray, actions: np.ndarray) -> np.ndarray:
        """reset[a, s] for every copy, bool."""
        return self.reset[np.asarray(actions, dtype=np.int64), np.asarray(states, dtype=np.int64)]

    def belief_update_batch(
        self,
        beliefs: np.ndarray,
        actions: np.ndarray,
        observations: np.ndarray,
        continued: np.ndarray | None = None,
    ) -> np.ndarray:
        """The Bayes filter applied to every row of ``beliefs`` (N, S); returns a new (N, S) array.

        ``continued`` (bool (N,), default all True) marks the copies whose episode went on after
        the action: their prior mass on states where the action ends the episode is dropped
        (that the episode continued is evidence too, e.g. a failed buy in Shopping).
        Raises ValueError naming the copies whose observation has zero probability.
        """
        beliefs = np.asarray(beliefs, dtype=np.float64)
        actions_ = np.asarray(actions, dtype=np.int64)
        keep = np.ones(len(beliefs), dtype=bool) if continued is None else np.asarray(continued)
        if keep.any():
            beliefs = beliefs.copy()
            beliefs[keep] *= ~self.reset[actions_[keep]]
            dead = np.flatnonzero(keep & (beliefs.sum(axis=1) <= 0.0))
            if dead.size:
                raise ValueError(
                    f"action {self._a(actions_[dead[0]])} ends the episode in every state the "
                    f"belief allows, so the episode cannot have continued ({dead.size} copies, "
                    f"first {dead[:5].tolist()}); pass continued=False for a terminal step"
                )
        actions = np.asarray(actions, dtype=np.int64)
        observations = np.asarray(observations, dtype=np.int64)
        posterior = np.empty_like(beliefs)
        # One sparse product per action value (the loop runs over actions, never over copies),
        # done on the transposed (S, copies) block so the likelihood gather stays small.
        for a in np.unique(actions):
            group = np.flatnonzero(actions == a)
            block = self._t_transposed[a] @ beliefs.T[:, group]
            block *= self.O[a][:, observations[group]]
            total = block.sum(axis=0)
            impossible = np.flatnonzero(total <= 0.0)
            if impossible.size:
                n = group[impossible[0]]
                raise ValueError(
                    f"observation {_label(self.observation_names, observations[n])} has zero "
                    f"probability after action {self._a(a)} under the current belief "
                    f"({impossible.size} copies, first {group[impossible[:5]].tolist()})"
                )
            block /= total
            posterior[group] = block.T
        return posterior

    # --- dense views and comparison -----------------------------------------------------------

    def dense_transitions(self) -> np.ndarray:
        """T as a dense (A, S, S) array (small models only)."""
        return np.stack([m.toarray() for m in self.T])

    def dense_rewards(self) -> np.ndarray:
        """R as a dense (A, S, S, O) array (small models only)."""
        return self.R.dense()

    def differences(self, other: TabularModel, atol: float = 1e-9) -> list[str]:
        """Human-readable differences in T, O, R (every entry), start and reset; empty if equal."""
        shape = (self.num_states, self.num_actions, self.num_observations)
        other_shape = (other.num_states, other.num_actions, other.num_observations)
        if shape != other_shape:
            return [f"(S, A, O) = {shape} vs {other_shape}"]
        found = []
        for a, (mine, theirs) in enumerate(zip(self.T, other.T)):
            diff = abs(mine - theirs).tocoo()
            if diff.nnz and diff.data.max() > atol:
                k = int(np.argmax(diff.data))
                s, t = int(diff.row[k]), int(diff.col[k])
                found.append(
                    f"T differs for action {self._a(a)} (e.g. state {self._s(s)} -> "
                    f"{self._s(t)}: {mine[s, t]} vs {theirs[s, t]})"
                )
        bad = np.argwhere((np.abs(self.O - other.O) > atol).any(axis=-1))
        if bad.size:
            a, s = bad[0]
            found.append(
                f"O differs in {len(bad)} rows, e.g. action {self._a(a)} next state {self._s(s)}"
            )
        found += self.R.differences(other.R, atol, self.action_names, self.state_names)
        if (np.abs(self.start - other.start) > atol).any():
            found.append(
                f"start differs: {np.flatnonzero(self.start > 0).tolist()} vs "
                f"{np.flatnonzero(other.start > 0).tolist()} (support)"
            )
        bad = np.argwhere(self.reset != other.reset)
        if bad.size:
            a, s = bad[0]
            found.append(
                f"reset differs in {len(bad)} entries, e.g. action {self._a(a)} state {self._s(s)}"
            )
        return found

    def allclose(self, other: TabularModel, atol: float = 1e-9) -> bool:
        """Whether T, O, R (every entry), start and reset agree within ``atol``."""
        return not self.differences(other, atol)

    def __repr__(self) -> str:
        return (
            f"TabularModel(S={self.num_states}, A={self.num_actions}, "
            f"O={self.num_observations}, reward overrides={self.R.num_overrides})"
        )


class TabularCore(BatchedCore):
    """N copies of a :class:`TabularModel` stepped together.

    Observations are ``Discrete(O + 1)``: index O is "no observation yet", the observation of
    every copy after reset (and after ``set_states``), since a tabular POMDP only emits an
    observation with a transition. States are ``Discrete(S)`` indices. With ``belief=True`` the
    exact belief over all S states (start distribution, then the Bayes filter) is tracked.
    """

    default_max_steps = 1000

    def __init__(self, model: TabularModel, num_envs: int, belief: bool = False):
        super().__init__(num_envs, belief)
        self.model = model
        self.no_observation = model.num_observations
        self.observation_space = gym.spaces.Discrete(model.num_observations + 1)
        self.action_space = gym.spaces.Discrete(model.num_actions)
        self.state_space = gym.spaces.Discrete(model.num_states)
        self._states = np.zeros(self.num_envs, dtype=np.int64)
        self.obs = np.full(self.num_envs, self.no_observation, dtype=np.int64)
        self._beliefs = np.tile(model.start, (self.num_envs, 1)) if self.track_belief else None

    def reset(self, mask: np.ndarray, rng: np.random.Generator) -> None:
        idx = np.flatnonzero(mask)
        self._states[idx] = self.model.sample_start(idx.size, rng)
        self.obs[idx] = self.no_observation
        if self._beliefs is not None:
            self._beliefs[idx] = self.model.start

    def step(self, actions: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        actions = np.asarray(actions, dtype=np.int64)
        states = self._states
        next_states = self.model.sample_next(states, actions, rng)
        obs = self.model.sample_obs(actions, next_states, rng)
        rewards = self.model.rewards(states, actions, next_states, obs)
        terminated = self.model.terminals(states, actions)
        if self._beliefs is not None:
            self._beliefs = self.model.belief_update_batch(
                self._beliefs, actions, obs, continued=~terminated
            )
        self._states = next_states
        self.obs = obs
        return rewards.astype(np.float64), terminated.astype(bool)

    def states(self) -> np.ndarray:
        return self._states.copy()

    def beliefs(self) -> np.ndarray:
        if self._beliefs is None:
            raise RuntimeError("this core was built with belief=False")
        return self._beliefs.copy()

    def belief_support(self, state: np.ndarray) -> np.ndarray:
        return np.arange(self.model.num_states)

    def reward_bound(self) -> float:
        """The largest |R[a, s, s', o]| of the model."""
        return float(np.abs(self.model.R.distinct_values()).max())

    def set_states(self, idx: np.ndarray, states: np.ndarray, elapsed: np.ndarray) -> None:
        """Put copies ``idx`` into ``states``; ``elapsed`` is unused (the model has no clock)."""
        idx = np.asarray(idx, dtype=np.int64)
        states = np.asarray(states, dtype=np.int64).reshape(idx.shape)
        if (states < 0).any() or (states >= self.model.num_states).any():
            raise ValueError(f"states must be in [0, {self.model.num_states}), got {states!r}")
        self._states[idx] = states
        self.obs[idx] = self.no_observation
        if self._beliefs is not None:
            self._beliefs[idx] = 0.0
            self._beliefs[idx, states] = 1.0
