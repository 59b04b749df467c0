"""Heaven-Hell-n and Shopping-n built directly as :class:`~envs.tabular.TabularModel` objects.

They follow the reference generators' models entry for entry (the tests check n = 3, 4 against
``heavenhell_{3,4}.pomdp`` and n = 5, 6 against ``shopping_{5,6}.v1.pomdp``), including the rows
of reset pairs, which hold the start distribution as in the files.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from envs.tabular import RewardTable, TabularModel

#: The discount the reference files declare (informational).
REFERENCE_DISCOUNT = 0.99


def _check_size(n: int, name: str) -> int:
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 1:
        raise ValueError(f"{name}(n) needs an integer n >= 1, got {n!r}")
    return int(n)


def _deterministic(next_state: np.ndarray) -> sp.csr_matrix:
    S = next_state.size
    return sp.csr_matrix((np.ones(S), (np.arange(S), next_state)), shape=(S, S))


def _with_reset_rows(matrix: sp.csr_matrix, rows: np.ndarray, start: np.ndarray) -> sp.csr_matrix:
    """``matrix`` with the given rows replaced by the start distribution."""
    keep = sp.diags((~np.isin(np.arange(matrix.shape[0]), rows)).astype(np.float64))
    starts = np.zeros(matrix.shape[0])
    starts[rows] = 1.0
    return (keep @ matrix + sp.csr_matrix(starts[:, None]) @ sp.csr_matrix(start[None, :])).tocsr()


def heavenhell(n: int) -> TabularModel:
    """Heaven-Hell-n: 4n+2 cells x heaven side, state ``side * (4n+2) + cell``.

    Cells 0..n form the corridor (0 = start, n = junction); W from the junction walks to the
    left terminal 2n, E to the right terminal 3n; S from cell 0 leads to 3n+1 and E along the
    bottom to the priest 4n+1, who shows the heaven side. Actions N S E W.
    """
    n = _check_size(n, "heavenhell")
    cells = 4 * n + 2
    S, A, O = 2 * cells, 4, 4 * n + 3
    junction, left_end, right_end, bottom, priest = n, 2 * n, 3 * n, 3 * n + 1, 4 * n + 1
    c = np.arange(cells)
    moves = {action: c.copy() for action in "NSEW"}
    moves["N"][:n] = c[:n] + 1
    moves["N"][bottom] = 0
    moves["S"][1 : n + 1] = c[1 : n + 1] - 1
    moves["S"][0] = bottom
    # Left arm n+1..2n is walked by W (outwards) and E (back); right arm 2n+1..3n the other way.
    moves["W"][junction] = n + 1
    moves["W"][n + 1 : left_end] = c[n + 1 : left_end] + 1
    moves["E"][n + 1] = junction
    moves["E"][n + 2 : left_end + 1] = c[n + 2 : left_end + 1] - 1
    moves["E"][junction] = left_end + 1
    moves["E"][left_end + 1 : right_end] = c[left_end + 1 : right_end] + 1
    moves["W"][left_end + 1] = junction
    moves["W"][left_end + 2 : right_end + 1] = c[left_end + 2 : right_end + 1] - 1
    moves["E"][bottom:priest] = c[bottom:priest] + 1
    moves["W"][bottom + 1 : priest + 1] = c[bottom + 1 : priest + 1] - 1

    start = np.zeros(S)
    start[[0, cells]] = 0.5
    terminals = np.array([left_end, right_end, cells + left_end, cells + right_end])
    T = [
        _with_reset_rows(
            _deterministic(np.concatenate([moves[a], cells + moves[a]])), terminals, start
        )
        for a in "NSEW"
    ]

    side, cell = np.divmod(np.arange(S), cells)
    emitted = np.where(cell == priest, priest + side, cell)
    observations = np.zeros((A, S, O))
    observations[:, np.arange(S), emitted] = 1.0

    # Heaven is the left terminal on side 0 and the right terminal on side 1.
    heaven = np.array([left_end, cells + right_end])
    hell = np.array([right_end, cells + left_end])
    base = np.zeros((A, S, O))
    base[:, heaven] = 1.0
    base[:, hell] = -1.0
    reset = np.zeros((A, S), dtype=bool)
    reset[:, terminals] = True
    return TabularModel(
        T,
        observations,
        RewardTable(base),
        start,
        reset,
        action_names=list("NSEW"),
        observation_names=[f"o{i}" for i in range(priest)] + ["left", "right"],
        discount=REFERENCE_DISCOUNT,
    )


def shopping(n: int) -> TabularModel:
    """Shopping-n: agent and item on an n x n grid, state ``((ax*n + ay)*n + ix)*n + iy``.

    Actions query, left (x-1), right (x+1), up (y+1), down (y-1), buy; moves clamp at the walls.
    query shows the item cell (observation n^2 + ix*n + iy), every other action the agent's new
    cell (ax*n + ay). Rewards: query -2, moves -1, buy -5 or +10 on the item (which ends the
    episode). Start: agent at (0, 0), item uniform over all n^2 cells.
    """
    n = _check_size(n, "shopping")
    cells = n * n
    S, A, O = cells * cells, 6, 2 * cells
    ax, ay, ix, iy = np.unravel_index(np.arange(S), (n, n, n, n))
    item = ix * n + iy

    def state(x: np.ndarray, y: np.ndarray) -> np.ndarray:
        return (x * n + y) * cells + item

    stay = np.arange(S)
    destinations = [
        stay,
        state(np.maximum(ax - 1, 0), ay),
        state(np.minimum(ax + 1, n - 1), ay),
        state(ax, np.minimum(ay + 1, n - 1)),
        state(ax, np.maximum(ay - 1, 0)),
        stay,
    ]
    start = np.zeros(S)
    start[:cells] = 1.0 / cells
    on_item = np.flatnonzero((ax == ix) & (ay == iy))
    T = [_deterministic(d) for d in destinations]
    T[5] = _with_reset_rows(T[5], on_item, start)

    observations = np.zeros((A, S, O))
    observations[0, stay, cells + item] = 1.0
    observations[1:, stay, ax * n + ay] = 1.0

    base = np.zeros((A, S, O))
    base[0] = -2.0
    base[1:5] = -1.0
    base[5] = -5.0
    base[5, on_item] = 10.0
    reset = np.zeros((A, S), dtype=bool)
    reset[5, on_item] = True
    grid = [f"{x}_{y}" for x in range(n) for y in range(n)]
    return TabularModel(
        T,
        observations,
        RewardTable(base),
        start,
        reset,
        state_names=[f"agent_{a}_item_{i}" for a in grid for i in grid],
        action_names=["query", "left", "right", "up", "down", "buy"],
        observation_names=[f"agent_{g}" for g in grid] + [f"item_{g}" for g in grid],
        discount=REFERENCE_DISCOUNT,
    )
