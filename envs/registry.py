"""The one registry of env facts: a frozen :class:`EnvEntry` per built-in env.

An entry holds everything ``envs`` knows about one env: its name and gymnasium id, the builder of
its batched core, the options it takes, its default episode cap and natural horizon, its optimal
return with the reasoning behind it, and a one-line description. A path to a ``.pomdp`` file gets an
entry made on demand by :func:`lookup`. :data:`GYM_IDS`, :data:`OPTIMAL_RETURNS`,
:func:`optimal_return`, :func:`names` and :func:`family` are views derived from :data:`REGISTRY`.
Per-agent training defaults are not env facts; they live in ``agents/configs/<env>.json``.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from types import MappingProxyType
from typing import Any

import numpy as np

from envs.carflag import CarFlagCore
from envs.cleaner import HORIZON, WALLS, CleanerCore
from envs.core import BatchedCore
from envs.errors import GradvarError
from envs.generators import heavenhell, shopping
from envs.pomdp_file import load_pomdp
from envs.tabular import TabularCore, TabularModel

#: Builds a core: ``build(num_envs, belief, **options)``.
CoreBuilder = Callable[..., BatchedCore]


class UnknownEnvError(ValueError, GradvarError):
    """An env name that is neither built in nor a path to a ``.pomdp`` file."""


@dataclass(frozen=True)
class EnvEntry:
    """The facts about one env.

    ``family`` is ``tabular``, ``car-flag`` or ``cleaner``. ``max_episode_steps`` is the cap that
    truncates episodes by default (None: none), ``horizon`` the fixed length after which the env
    itself ends every episode (None: episodes end otherwise). ``options`` are the keyword options
    ``build`` takes beyond ``num_envs`` and ``belief``. ``gym_id``, ``optimal_return`` and
    ``optimal_return_reason`` are None for ``.pomdp`` files.
    """

    name: str
    family: str
    build: CoreBuilder
    description: str
    max_episode_steps: int | None
    horizon: int | None = None
    options: tuple[str, ...] = ()
    gym_id: str | None = None
    optimal_return: float | None = None
    optimal_return_reason: str | None = None


def _tabular(model_fn: Callable[[], TabularModel]) -> CoreBuilder:
    """A builder of cores over the model ``model_fn`` makes, made once on first use."""
    cache: list[TabularModel] = []

    def build(num_envs: int, belief: bool, **options: Any) -> BatchedCore:
        if not cache:
            cache.append(model_fn())
        return TabularCore(cache[0], num_envs, belief=belief, **options)

    return build


def _heavenhell(n: int) -> EnvEntry:
    return EnvEntry(
        name=f"heavenhell-{n}",
        family="tabular",
        build=_tabular(lambda: heavenhell(n)),
        description=f"Heaven-Hell-{n}: up a {n}-cell corridor, then left or right to heaven "
        f"(+1) or hell (-1); a priest down a side path tells which is which",
        max_episode_steps=TabularCore.default_max_steps,
        gym_id=f"gradvar/HeavenHell-{n}-v0",
        optimal_return=1.0,
        optimal_return_reason="+1 at heaven: visit the priest, then walk to heaven's end",
    )


def _shopping(n: int) -> EnvEntry:
    return EnvEntry(
        name=f"shopping-{n}",
        family="tabular",
        build=_tabular(lambda: shopping(n)),
        description=f"Shopping-{n}: find an unseen item on a {n}x{n} grid (query -2, move -1) "
        f"and buy it (+10; a wrong buy -5)",
        max_episode_steps=TabularCore.default_max_steps,
        gym_id=f"gradvar/Shopping-{n}-v0",
        # E|d| = 2 * mean(0, .., n - 1) = n - 1.
        optimal_return=float(-2 - (n - 1) + 10),
        optimal_return_reason=(
            f"query once (-2), walk to the item (-E|d|, the expected Manhattan distance from "
            f"(0, 0): {n - 1} on {n}x{n}), buy (+10); no policy does better, since any wrong buy "
            f"costs -5"
        ),
    )


_ENTRIES = [
    _heavenhell(3),
    _heavenhell(4),
    _shopping(5),
    _shopping(6),
    EnvEntry(
        name="car-flag",
        family="car-flag",
        build=lambda num_envs, belief, **o: CarFlagCore(num_envs, belief=belief, **o),
        description="Car-Flag: drive a 1-D car to the end of the road that a priest's band "
        "shows is heaven (+1) rather than hell (-1)",
        max_episode_steps=CarFlagCore.default_max_steps,
        gym_id="gradvar/CarFlag-v0",
        optimal_return=1.0,
        optimal_return_reason="+1 at heaven",
    ),
    EnvEntry(
        name="cleaner",
        family="cleaner",
        build=lambda num_envs, belief, **o: CleanerCore(num_envs, belief=belief, **o),
        description=f"Cleaner: two robots that see 3x3 windows clean a {WALLS.shape[0]}x"
        f"{WALLS.shape[1]} maze in {HORIZON} steps, +1 per cell cleaned",
        max_episode_steps=CleanerCore.default_max_steps,
        horizon=HORIZON,
        options=("time_in_state",),
        gym_id="gradvar/Cleaner-v0",
        # Every free cell starts dirty, the start cell included.
        optimal_return=float(np.count_nonzero(~WALLS)),
        optimal_return_reason=f"all {np.count_nonzero(~WALLS)} dirty cells cleaned, an upper "
        f"bound (whether two robots reach it in {HORIZON} steps is not "
        f"known)",
    ),
]

#: The built-in envs by name, in the order :func:`names` lists them (read-only).
REGISTRY: Mapping[str, EnvEntry] = MappingProxyType({entry.name: entry for entry in _ENTRIES})

#: gymnasium ids of the built-in envs.
GYM_IDS: dict[str, str] = {name: entry.gym_id for name, entry in REGISTRY.items()}

#: The best expected undiscounted return of each built-in env (what learning curves are drawn
#: against); ``REGISTRY[name].optimal_return_reason`` says why.
OPTIMAL_RETURNS: dict[str, float] = {name: entry.optimal_return for name, entry in REGISTRY.items()}


def names() -> list[str]:
    """The built-in env names (any path to a ``.pomdp`` file is accepted too)."""
    return list(REGISTRY)


def lookup(name: str | os.PathLike) -> EnvEntry:
    """The entry of a built-in env name or of a path to a ``.pomdp`` file.

    Raises :class:`UnknownEnvError` for anything else, naming the valid names, and for a
    ``.pomdp`` path that is not a file.
    """
    if isinstance(name, os.PathLike):
        name = os.fspath(name)
    if not isinstance(name, str):
        raise UnknownEnvError(f"env name must be a string or path, got {name!r}")
    if name in REGISTRY:
        return REGISTRY[name]
    if name.endswith(".pomdp"):
        if not os.path.isfile(name):
            raise UnknownEnvError(f"no such .pomdp file: {name!r}")
        return EnvEntry(
            name=name,
            family="tabular",
            build=_tabular(lambda: load_pomdp(name)),
            description=f"the POMDP in {name}",
            max_episode_steps=TabularCore.default_max_steps,
        )
    raise UnknownEnvError(
        f"unknown env {name!r}; valid names: {', '.join(names())}, or a path to a .pomdp file"
    )


def family(name: str | os.PathLike) -> str:
    """``tabular``, ``car-flag`` or ``cleaner``: the kind of env a name denotes."""
    return lookup(name).family


def optimal_return(name: str) -> float | None:
    """The optimal undiscounted return of a built-in env, None where unknown (``.pomdp`` files)."""
    return OPTIMAL_RETURNS.get(name)
