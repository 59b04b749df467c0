"""Batched on-policy sampling of whole episodes into padded episode batches.

Each copy of the batched env contributes exactly its first episode after a reset, so a batch of B
episodes is B i.i.d. episodes of the current policy (collecting the first B episodes to finish
from a pool of copies would over-represent short episodes).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, fields, replace
from typing import NamedTuple

import numpy as np
import torch

from envs.core import BatchedEnv

#: (prev_actions (B,), obs (B,...), prev_rewards (B,), hidden) -> (logits (B, A), next hidden)
PolicyStep = Callable[
    [torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor], tuple[torch.Tensor, torch.Tensor]
]


@dataclass
class EpisodeBatch:
    """B whole episodes, padded to the longest (T steps).

    ``obs`` and ``states`` have T + 1 positions: o_0..o_{T_b} with o_{T_b} the observation after
    the last action (used to bootstrap at a time-limit cut); positions past an episode's end are
    padding (zeros) and every loss masks them.
    """

    obs: torch.Tensor
    states: torch.Tensor
    actions: torch.Tensor
    rewards: torch.Tensor
    lengths: torch.Tensor
    terminated: torch.Tensor
    truncated: torch.Tensor
    num_actions: int
    beliefs: torch.Tensor | None = None
    seeds: int = 1
    """How many seeds' episodes the batch holds, in equal blocks, seed-major: the batch of a
    seed-stacked agent (``agents.stacked``), whose every block meets its own seed's weights."""

    @property
    def batch_size(self) -> int:
        return int(self.actions.shape[0])

    @property
    def horizon(self) -> int:
        return int(self.actions.shape[1])

    @property
    def mask(self) -> torch.Tensor:
        """(B, T) float: 1 on real steps."""
        t = torch.arange(self.horizon, device=self.lengths.device)
        return (t[None, :] < self.lengths[:, None]).float()

    @property
    def padded(self) -> bool:
        """Whether some episode is shorter than the batch (the positions past it are padding)."""
        return bool((self.lengths < self.horizon).any())

    @property
    def skip_padding(self) -> bool:
        """Whether the heads run on the real positions only: in a padded batch of one seed (a
        stacked agent's layers need the equal seed blocks of every position, and mask them)."""
        return self.seeds == 1 and self.padded

    @property
    def positions(self) -> torch.Tensor:
        """(B, T+1) bool: the positions 0..T_b of every episode (its steps and its last
        observation), the ones at which values are read."""
        t = torch.arange(self.horizon + 1, device=self.lengths.device)
        return t[None, :] <= self.lengths[:, None]

    @property
    def prev_actions(self) -> torch.Tensor:
        """(B, T+1): a_{t-1}, with ``num_actions`` ("nothing yet") at t = 0."""
        first = torch.full(
            (self.batch_size, 1), self.num_actions, dtype=torch.long, device=self.actions.device
        )
        return torch.cat([first, self.actions], dim=1)

    @property
    def prev_rewards(self) -> torch.Tensor:
        """(B, T+1): r_{t-1}, 0 at t = 0."""
        first = torch.zeros(self.batch_size, 1, device=self.rewards.device)
        return torch.cat([first, self.rewards], dim=1)

    @property
    def num_steps(self) -> int:
        return int(self.lengths.sum())

    def returns(self, gamma: float = 1.0) -> torch.Tensor:
        """(B,) discounted return of each episode (undiscounted by default)."""
        disc = gamma ** torch.arange(self.horizon, dtype=torch.float64, device=self.rewards.device)
        return (self.rewards.double() * self.mask.double() * disc).sum(1)

    def select(self, idx: torch.Tensor | np.ndarray | slice) -> EpisodeBatch:
        """A sub-batch of episodes, trimmed to its own longest episode."""
        lengths = self.lengths[idx]
        T = int(lengths.max()) if len(lengths) else 0
        out = {}
        for f in fields(self):
            value = getattr(self, f.name)
            if isinstance(value, torch.Tensor) and f.name != "lengths":
                value = value[idx]
                if value.dim() >= 2 and f.name not in ("terminated", "truncated"):
                    value = (
                        value[:, : T + 1]
                        if f.name in ("obs", "states", "beliefs")
                        else value[:, :T]
                    )
            out[f.name] = value
        out["lengths"] = lengths
        return replace(self, **out)

    @staticmethod
    def concat(batches: list[EpisodeBatch]) -> EpisodeBatch:
        """Episodes of several batches in one (padded to the longest)."""
        T = max(b.horizon for b in batches)

        def pad(x: torch.Tensor, length: int) -> torch.Tensor:
            extra = length - x.shape[1]
            if extra == 0:
                return x
            return torch.cat([x, x.new_zeros(x.shape[0], extra, *x.shape[2:])], dim=1)

        first = batches[0]
        beliefs = None
        if first.beliefs is not None:
            beliefs = torch.cat([pad(b.beliefs, T + 1) for b in batches])
        return EpisodeBatch(
            obs=torch.cat([pad(b.obs, T + 1) for b in batches]),
            states=torch.cat([pad(b.states, T + 1) for b in batches]),
            actions=torch.cat([pad(b.actions, T) for b in batches]),
            rewards=torch.cat([pad(b.rewards, T) for b in batches]),
            lengths=torch.cat([b.lengths for b in batches]),
            terminated=torch.cat([b.terminated for b in batches]),
            truncated=torch.cat([b.truncated for b in batches]),
            num_actions=first.num_actions,
            beliefs=beliefs,
        )


def seed_means(x: torch.Tensor, seeds: int) -> torch.Tensor:
    """(B,) per-episode values -> (seeds,) means over each seed's block of episodes; one seed
    gives the plain mean (a 0-dim tensor, as before seeds existed)."""
    if seeds == 1:
        return x.mean()
    return x.view(seeds, -1).mean(1)


def as_tensor(x: np.ndarray, copy: bool = True, device: torch.device | str = "cpu") -> torch.Tensor:
    """Env arrays as the policy reads them, on ``device``: ints int64, bools as they are,
    floats float32.

    A copy unless ``copy=False``, which on CPU shares ``x``'s memory where it has the dtype
    already.
    """
    if x.dtype.kind in "iu":
        tensor = torch.from_numpy(x.astype(np.int64, copy=copy))
    elif x.dtype == np.bool_:
        tensor = torch.from_numpy(x.copy() if copy else x)
    else:
        tensor = torch.from_numpy(x.astype(np.float32, copy=copy))
    return tensor.to(device)


@torch.no_grad()
def sample_episodes(
    env: BatchedEnv,
    policy_step: PolicyStep,
    initial_hidden: torch.Tensor,
    generator: torch.Generator,
    greedy: bool = False,
) -> EpisodeBatch:
    """Play the first episode of every copy of ``env`` (after a reset) with the policy.

    All copies step together; a copy that has finished keeps stepping (auto-reset) but its data
    is ignored, which costs less than reshaping the batch every step. The batch lives on the
    device of ``initial_hidden`` (the policy's); the sampling noise is drawn on the device of
    ``generator``.
    """
    return sample_seed_blocks([env], policy_step, initial_hidden, [generator], greedy)


@dataclass
class _Block:
    """One seed's env in :func:`sample_seed_blocks`: what its copies observe now."""

    env: BatchedEnv
    obs: np.ndarray
    state: np.ndarray
    belief: np.ndarray | None
    active: bool = True
    """Whether it still steps: some copy of it runs."""
    rewards: np.ndarray | None = None
    """Its last step's rewards."""


class _Step(NamedTuple):
    """One step of a block: rewards, terminations, truncations, and the observations, states
    and beliefs that follow each transition (for a copy ending now: its final ones)."""

    rewards: np.ndarray
    terminated: np.ndarray
    truncated: np.ndarray
    next_obs: np.ndarray
    next_state: np.ndarray
    next_belief: np.ndarray | None


def _step_block(block: _Block, actions: np.ndarray) -> _Step:
    """Step ``block``'s env with ``actions``, or, once none of its copies runs, repeat its last
    outputs (nothing of them is kept, and its streams do not advance)."""
    if not block.active:
        return _Step(
            np.zeros_like(block.rewards),
            np.zeros(len(actions), dtype=bool),
            np.zeros(len(actions), dtype=bool),
            block.obs,
            block.state,
            block.belief,
        )
    o, rewards, term, trunc, info = block.env.step(actions)
    done = term | trunc
    # the copies ending now report their last observation and state in final_* entries
    next_obs, next_state = o, info["state"]
    next_belief = info.get("belief") if block.belief is not None else None
    if done.any():
        next_obs = np.where(_expand(done, o), info["final_obs"], o)
        next_state = np.where(_expand(done, next_state), info["final_state"], next_state)
        if block.belief is not None:
            next_belief = np.where(done[:, None], info["final_belief"], next_belief)
    block.obs, block.state, block.rewards = o, info["state"], rewards
    if block.belief is not None:
        block.belief = info["belief"]
    return _Step(rewards, term, trunc, next_obs, next_state, next_belief)


def _draw_actions(
    logits: torch.Tensor,
    greedy: bool,
    generators: list[torch.Generator],
    blocks: list[_Block],
    rows: list[slice],
) -> torch.Tensor:
    """Actions from ``logits``: greedy, or sampled with each active block's own generator."""
    if greedy:
        return logits.argmax(-1)
    # Gumbel-max: argmax(logits + G), G = -log E, E ~ Exp(1), is a draw from softmax(logits)
    # in three small ops; multinomial over softmax cost twice as much. The noise is drawn
    # where the generator is (CPU in training), so the random stream, and so a resume from a
    # checkpoint, is the same whatever the policy's device
    if len(blocks) == 1:
        noise = torch.empty_like(logits, device=generators[0].device)
        noise = noise.exponential_(generator=generators[0])
    else:
        noise = torch.ones(logits.shape, device=generators[0].device)
        for k, gen in enumerate(generators):
            if blocks[k].active:
                noise[rows[k]].exponential_(generator=gen)
    return (logits - noise.log_().to(logits.device)).argmax(-1)


@torch.no_grad()
def sample_seed_blocks(
    envs: list[BatchedEnv],
    policy_step: PolicyStep,
    initial_hidden: torch.Tensor,
    generators: list[torch.Generator],
    greedy: bool = False,
) -> EpisodeBatch:
    """:func:`sample_episodes` of several seeds at once: seed k's episodes come from
    ``envs[k]`` (all with the same number of copies) and its actions from ``generators[k]``,
    with one ``policy_step`` for all (a seed-stacked agent's: rows seed-major); the batch has
    ``seeds = len(envs)``.

    A seed's env steps, and its generator draws, only while some copy of its own runs, so each
    seed's streams advance exactly as in a run of that seed alone, whatever the others' episode
    lengths. Rows of a seed that has finished are fed its last observation; their outputs are
    ignored.
    """
    per = envs[0].num_envs
    n = per * len(envs)
    rows = [slice(k * per, (k + 1) * per) for k in range(len(envs))]
    device = initial_hidden.device
    num_actions = int(envs[0].single_action_space.n)
    resets = [env.reset() for env in envs]
    track_belief = "belief" in resets[0][1]
    blocks = [
        _Block(env, o, info["state"], info["belief"] if track_belief else None)
        for env, (o, info) in zip(envs, resets)
    ]

    def joined(parts: list[np.ndarray]) -> np.ndarray:
        return parts[0] if len(parts) == 1 else np.concatenate(parts)

    obs = joined([b.obs for b in blocks])
    obs_buf, state_buf, act_buf, rew_buf = [obs], [joined([b.state for b in blocks])], [], []
    belief_buf = [joined([b.belief for b in blocks])] if track_belief else []
    lengths = np.zeros(n, dtype=np.int64)
    terminated = np.zeros(n, dtype=bool)
    truncated = np.zeros(n, dtype=bool)
    running = np.ones(n, dtype=bool)
    h = initial_hidden
    prev_a = torch.full((n,), num_actions, dtype=torch.long, device=device)
    prev_r = torch.zeros(n, device=device)
    while running.any():
        logits, h = policy_step(prev_a, as_tensor(obs, device=device), prev_r, h)
        actions = _draw_actions(logits, greedy, generators, blocks, rows)
        actions_np = actions.cpu().numpy()
        steps = [_step_block(b, actions_np[r]) for b, r in zip(blocks, rows)]
        obs, rewards = joined([b.obs for b in blocks]), joined([s.rewards for s in steps])
        term, trunc = joined([s.terminated for s in steps]), joined([s.truncated for s in steps])
        done = term | trunc
        act_buf.append(actions_np)
        rew_buf.append(rewards)
        obs_buf.append(joined([s.next_obs for s in steps]))
        state_buf.append(joined([s.next_state for s in steps]))
        if track_belief:
            belief_buf.append(joined([s.next_belief for s in steps]))
        lengths += running
        ending = running & done
        terminated |= ending & term
        truncated |= ending & trunc & ~term
        running &= ~done
        for b, r in zip(blocks, rows):
            b.active = bool(running[r].any())
        prev_a, prev_r = actions, torch.from_numpy(rewards.astype(np.float32)).to(device)
    T = len(act_buf)
    valid_next = np.arange(T + 1)[None, :] <= lengths[:, None]
    valid = np.arange(T)[None, :] < lengths[:, None]

    def stack(buf: list[np.ndarray], keep: np.ndarray) -> torch.Tensor:
        # one copy of the buffers (Cleaner's states are 43 MB for 32 episodes), zeroed in place
        arr = np.stack(buf, axis=1)
        arr[~keep] = 0
        return as_tensor(arr, copy=False, device=device)

    return EpisodeBatch(
        obs=stack(obs_buf, valid_next),
        states=stack(state_buf, valid_next),
        actions=stack(act_buf, valid),
        rewards=stack(rew_buf, valid),
        lengths=torch.from_numpy(lengths).to(device),
        terminated=torch.from_numpy(terminated).to(device),
        truncated=torch.from_numpy(truncated).to(device),
        num_actions=num_actions,
        beliefs=stack(belief_buf, valid_next) if track_belief else None,
        seeds=len(blocks),
    )


def _expand(mask: np.ndarray, like: np.ndarray) -> np.ndarray:
    """Broadcast a mask over the trailing dims of ``like``."""
    return mask.reshape(mask.shape + (1,) * (like.ndim - mask.ndim))
