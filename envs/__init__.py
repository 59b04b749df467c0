"""The benchmark POMDPs as gymnasium envs that expose the hidden state.

Public API: :func:`make`, :func:`make_batched`, :func:`names`, :func:`load_pomdp`, and the
generators :func:`heavenhell` and :func:`shopping`. The facts about each built-in env (gymnasium
id, cap, optimal return, ...) live in one registry, :data:`REGISTRY` (see :mod:`envs.registry`).
Importing the package registers every built-in env with gymnasium under ``gradvar/<Name>-v0``:
``gymnasium.make`` gives the single env in a ``TimeLimit`` of the env's cap (none for Cleaner,
whose 200-step end is built in), and ``gymnasium.make_vec(id, num_envs=N)`` the batched env.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym

from envs.core import BatchedCore, BatchedEnv, SingleEnv
from envs.errors import GradvarError
from envs.generators import heavenhell, shopping
from envs.pomdp_file import PomdpFormatError, load_pomdp
from envs.registry import (
    GYM_IDS,
    OPTIMAL_RETURNS,
    REGISTRY,
    EnvEntry,
    UnknownEnvError,
    family,
    lookup,
    names,
    optimal_return,
)
from envs.tabular import TabularModel

__all__ = [
    "make",
    "make_batched",
    "names",
    "load_pomdp",
    "heavenhell",
    "shopping",
    "TabularModel",
    "PomdpFormatError",
    "SingleEnv",
    "BatchedEnv",
    "BatchedCore",
    "UnknownEnvError",
    "GYM_IDS",
    "family",
    "OPTIMAL_RETURNS",
    "optimal_return",
    "GradvarError",
    "REGISTRY",
    "EnvEntry",
    "lookup",
]

_DEFAULT = "default"


def _build(
    name: str, num_envs: int, belief: bool, max_steps: int | None | str, options: dict[str, Any]
) -> tuple[BatchedCore, int | None]:
    """The core of env ``name`` and its step limit (the registry's cap where ``max_steps`` is
    the default)."""
    entry = lookup(name)
    bad = sorted(set(options) - set(entry.options))
    if bad:
        raise ValueError(
            f"bad option(s) {bad} for env {name!r}; valid: {list(entry.options) or 'none'}"
        )
    limit = entry.max_episode_steps if max_steps == _DEFAULT else max_steps
    return entry.build(num_envs, belief, **options), limit  # type: ignore[return-value]


def make(
    name: str, *, belief: bool = False, max_steps: int | None | str = _DEFAULT, **options: Any
) -> SingleEnv:
    """One env by name (see :func:`names`) or ``.pomdp`` path.

    ``belief=True`` adds the exact P(s_t | h_t) to the infos. ``max_steps`` truncates episodes
    (default: the ``max_episode_steps`` of the env's registry entry, 1000 steps as the reference
    has it, none for Cleaner, which ends at 200 steps by itself; None: no limit). Other options go
    to the env family (e.g. ``time_in_state=True`` for Cleaner).
    """
    core, limit = _build(name, 1, belief, max_steps, options)
    return SingleEnv(core, max_steps=limit)


def make_batched(
    name: str,
    num_envs: int,
    seed: int | None = None,
    *,
    belief: bool = False,
    max_steps: int | None | str = _DEFAULT,
    **options: Any,
) -> BatchedEnv:
    """``num_envs`` copies of an env stepped together in numpy, with same-step autoreset."""
    if int(num_envs) < 1:
        raise ValueError(f"num_envs must be >= 1, got {num_envs}")
    core, limit = _build(name, int(num_envs), belief, max_steps, options)
    return BatchedEnv(core, max_steps=limit, seed=seed)


def _gym_env(name: str, max_steps: int | None = None, **kwargs: Any) -> SingleEnv:
    """The entry point of ``gymnasium.make``: the single env with no step limit of its own.

    gymnasium wraps it in a ``TimeLimit`` of the registered cap (or of ``max_episode_steps``), so
    an inner cap would cut longer limits short; ``max_steps`` still sets one where asked for.
    """
    return make(name, max_steps=max_steps, **kwargs)


def _gym_vector_env(
    name: str, num_envs: int, max_episode_steps: int | None = None, **kwargs: Any
) -> BatchedEnv:
    """The entry point of ``gymnasium.make_vec``: :class:`BatchedEnv` itself, not a wrapper.

    gymnasium passes the registered cap as ``max_episode_steps`` unless the caller gave one; -1
    means no limit, as it does for ``gymnasium.make``.
    """
    if "max_steps" in kwargs:
        raise ValueError(
            "gymnasium.make_vec takes the step limit as max_episode_steps "
            "(an integer >= 1, None or -1 for no limit), not max_steps"
        )
    limit = None if max_episode_steps == -1 else max_episode_steps
    return make_batched(name, num_envs, max_steps=limit, **kwargs)


def _register() -> None:
    for entry in REGISTRY.values():
        if entry.gym_id not in gym.registry:
            gym.register(
                id=entry.gym_id,
                entry_point=_gym_env,
                vector_entry_point=_gym_vector_env,
                max_episode_steps=entry.max_episode_steps,
                kwargs={"name": entry.name},
            )


_register()
