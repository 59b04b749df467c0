"""The benchmark POMDPs as gymnasium envs that expose the hidden state.

Public API: :func:`make`, :func:`make_batched`, :func:`names`, :func:`load_pomdp`, and the
generators :func:`heavenhell` and :func:`shopping`. Importing the package registers every built-in
env with gymnasium under ``gradvar/<Name>-v0``.
"""

from __future__ import annotations

import os
from typing import Any, Callable

import gymnasium as gym

from envs.carflag import CarFlagCore
from envs.cleaner import CleanerCore
from envs.core import BatchedCore, BatchedEnv, SingleEnv
from envs.errors import GradvarError
from envs.generators import heavenhell, shopping
from envs.pomdp_file import PomdpFormatError, load_pomdp
from envs.tabular import TabularCore, TabularModel

__all__ = [
    "make", "make_batched", "names", "load_pomdp", "heavenhell", "shopping", "TabularModel",
    "PomdpFormatError", "SingleEnv", "BatchedEnv", "BatchedCore", "UnknownEnvError",
    "GYM_IDS", "family", "OPTIMAL_RETURNS", "optimal_return", "GradvarError",
]

_DEFAULT = "default"


class UnknownEnvError(ValueError, GradvarError):
    """An env name that is neither built in nor a path to a ``.pomdp`` file."""


def _tabular(model_fn: Callable[[], TabularModel]) -> Callable[..., BatchedCore]:
    cache: list[TabularModel] = []

    def build(num_envs: int, belief: bool, **options: Any) -> BatchedCore:
        if not cache:
            cache.append(model_fn())
        return TabularCore(cache[0], num_envs, belief=belief, **options)

    return build


_BUILTIN: dict[str, Callable[..., BatchedCore]] = {
    "heavenhell-3": _tabular(lambda: heavenhell(3)),
    "heavenhell-4": _tabular(lambda: heavenhell(4)),
    "shopping-5": _tabular(lambda: shopping(5)),
    "shopping-6": _tabular(lambda: shopping(6)),
    "car-flag": lambda num_envs, belief, **o: CarFlagCore(num_envs, belief=belief, **o),
    "cleaner": lambda num_envs, belief, **o: CleanerCore(num_envs, belief=belief, **o),
}

#: gymnasium ids of the built-in envs.
GYM_IDS = {
    "heavenhell-3": "gradvar/HeavenHell-3-v0",
    "heavenhell-4": "gradvar/HeavenHell-4-v0",
    "shopping-5": "gradvar/Shopping-5-v0",
    "shopping-6": "gradvar/Shopping-6-v0",
    "car-flag": "gradvar/CarFlag-v0",
    "cleaner": "gradvar/Cleaner-v0",
}


#: The best expected undiscounted return of each built-in env (what learning curves are drawn
#: against). Heaven-Hell: +1 at heaven. Shopping: query once (-2), walk to the item (-E|d|, the
#: Manhattan distance from (0, 0): 4 on 5x5, 5 on 6x6), buy (+10); no policy does better, since
#: any wrong buy costs -5. Car-Flag: +1 at heaven. Cleaner: all 71 dirty cells cleaned, an upper
#: bound (whether two robots reach it in 200 steps is not known).
OPTIMAL_RETURNS: dict[str, float] = {
    "heavenhell-3": 1.0, "heavenhell-4": 1.0, "shopping-5": 4.0, "shopping-6": 3.0,
    "car-flag": 1.0, "cleaner": 71.0,
}


def optimal_return(name: str) -> float | None:
    """The optimal undiscounted return of a built-in env, None where unknown (``.pomdp`` files)."""
    return OPTIMAL_RETURNS.get(name)


def names() -> list[str]:
    """The built-in env names (any path to a ``.pomdp`` file is accepted too)."""
    return list(_BUILTIN)


def family(name: str | os.PathLike) -> str:
    """``tabular``, ``car-flag`` or ``cleaner``: the kind of env a name denotes."""
    if name in ("car-flag", "cleaner"):
        return name
    _builder(name)  # raises for unknown names
    return "tabular"


def _builder(name: str | os.PathLike) -> Callable[..., BatchedCore]:
    if isinstance(name, os.PathLike):
        name = os.fspath(name)
    if not isinstance(name, str):
        raise UnknownEnvError(f"env name must be a string or path, got {name!r}")
    if name in _BUILTIN:
        return _BUILTIN[name]
    if name.endswith(".pomdp"):
        if not os.path.isfile(name):
            raise UnknownEnvError(f"no such .pomdp file: {name!r}")
        return _tabular(lambda: load_pomdp(name))
    raise UnknownEnvError(
        f"unknown env {name!r}; valid names: {', '.join(names())}, or a path to a .pomdp file"
    )


#: The options each family takes beyond ``num_envs`` and ``belief``.
_OPTIONS = {"car-flag": (), "cleaner": ("time_in_state",), "tabular": ()}


def _core(name: str, num_envs: int, belief: bool, options: dict[str, Any]) -> BatchedCore:
    build = _builder(name)
    valid = _OPTIONS[family(name)]
    bad = sorted(set(options) - set(valid))
    if bad:
        raise ValueError(f"bad option(s) {bad} for env {name!r}; valid: {list(valid) or 'none'}")
    return build(num_envs, belief, **options)


def _limit(core: BatchedCore, max_steps: int | None | str) -> int | None:
    return core.default_max_steps if max_steps == _DEFAULT else max_steps  # type: ignore[return-value]


def make(name: str, *, belief: bool = False, max_steps: int | None | str = _DEFAULT,
         **options: Any) -> SingleEnv:
    """One env by name (see :func:`names`) or ``.pomdp`` path.

    ``belief=True`` adds the exact P(s_t | h_t) to the infos. ``max_steps`` truncates episodes
    (default: 1000 steps for envs with no natural end, as the reference does; None: no limit).
    Other options go to the env family (e.g. ``time_in_state=True`` for Cleaner).
    """
    core = _core(name, 1, belief, options)
    return SingleEnv(core, max_steps=_limit(core, max_steps))


def make_batched(name: str, num_envs: int, seed: int | None = None, *, belief: bool = False,
                 max_steps: int | None | str = _DEFAULT, **options: Any) -> BatchedEnv:
    """``num_envs`` copies of an env stepped together in numpy, with same-step autoreset."""
    if int(num_envs) < 1:
        raise ValueError(f"num_envs must be >= 1, got {num_envs}")
    core = _core(name, int(num_envs), belief, options)
    return BatchedEnv(core, max_steps=_limit(core, max_steps), seed=seed)


def _register() -> None:
    for name, gym_id in GYM_IDS.items():
        if gym_id not in gym.registry:
            gym.register(id=gym_id, entry_point=make, kwargs={"name": name})


_register()
