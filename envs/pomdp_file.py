"""Reader for Cassandra's ``.pomdp`` format with Baisero's ``reset`` extension.

Grammar accepted (free-form: whitespace, including newlines, only separates tokens; ``#`` starts a
comment; a statement runs until the next statement keyword followed by ``:``)::

    preamble, any order:  discount: x | values: reward | states: N | states: name..  (same for
                          actions: and observations:)
    then at most once:    start: uniform | start: p1 .. pS | start: <state>
                          | start include: <state>.. | start exclude: <state>..
    then, in any order:   T: a : s : s' p | T: a : s <row of S> | T: a : s uniform | T: a : s reset
                          | T: a <S x S matrix> | T: a identity | T: a uniform
                          O: a : s' : o p | O: a : s' <row of O> | O: a : s' uniform
                          | O: a <S x O matrix> | O: a uniform
                          R: a : s : s' : o r | R: a : s : s' <row of O> | R: a : s <S x O matrix>

An index is an integer, a declared name, or ``*`` (all). Entries apply in file order and later
ones overwrite earlier ones. ``T: a : s reset`` marks (s, a) as ending the episode and sets the row
to the start distribution; as in the reference parser the mark stays even if a later entry
rewrites that row. A missing ``start`` means uniform; ``values: cost`` is rejected.

The start distribution and the rows of T and O (checked on the final model) must sum to 1. Files of
the public POMDP collections print probabilities to about six decimals, so their sums are off by up
to some 1e-5: a sum within :data:`ROUNDING_TOL` (1e-4) of 1 is renormalised to 1, with a
:class:`PomdpRoundingWarning` naming the line; a sum further off is refused.
"""

from __future__ import annotations

import re
import warnings
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import scipy.sparse as sp

from envs.errors import GradvarError
from envs.tabular import ROW_SUM_TOL, RewardTable, TabularModel

_PREAMBLE = ("discount", "values", "states", "actions", "observations")
_STATEMENTS = frozenset(_PREAMBLE + ("start", "T", "O", "R"))
_RESERVED = _STATEMENTS | {"uniform", "identity", "reset", "include", "exclude"}
_KIND_OF = {"states": "state", "actions": "action", "observations": "observation"}

_TOKEN = re.compile(
    r"""
    (?P<newline>\n)
  | (?P<space>[^\S\n]+)
  | (?P<comment>\#[^\n]*)
  | (?P<number>[+-]?(?:\d+\.\d*|\.\d+|\d+)(?:[eE][+-]?\d+)?)(?![\w.\-])
  | (?P<name>[A-Za-z_][\w\-.]*)
  | (?P<colon>:)
  | (?P<star>\*)
  | (?P<bad>\S+)
""",
    re.VERBOSE,
)
_INTEGER = re.compile(r"\d+")

#: How far from 1 the start distribution or a row of T or O in a file may sum and still load,
#: renormalised: six printed decimals round each entry by up to 5e-7, so a row of up to 200 nonzero
#: entries stays within it. Sums within ROW_SUM_TOL of 1 (the model's own check) are kept as
#: written, so every file that loaded before loads to the same numbers.
ROUNDING_TOL = 1e-4


class PomdpRoundingWarning(UserWarning):
    """Probabilities of a ``.pomdp`` file summed to 1 only within ROUNDING_TOL; renormalised."""


class PomdpFormatError(ValueError, GradvarError):
    """An unreadable ``.pomdp`` file; the message names the file, the line and the problem."""

    def __init__(self, source: str, line: int, problem: str):
        super().__init__(f"{source}, line {line}: {problem}")
        self.source = source
        self.line = line
        self.problem = problem


@dataclass(frozen=True)
class _Token:
    kind: str  # number | name | colon | star | end
    text: str
    line: int


def _tokenize(text: str, source: str) -> list[_Token]:
    tokens, line = [], 1
    for match in _TOKEN.finditer(text):
        kind = match.lastgroup
        if kind == "newline":
            line += 1
        elif kind == "bad":
            raise PomdpFormatError(source, line, f"unexpected text {match.group()!r}")
        elif kind not in ("space", "comment"):
            tokens.append(_Token(kind, match.group(), line))
    tokens.append(_Token("end", "end of file", line))
    return tokens


ALL = slice(None)
Index = int | slice


def _span(index: Index, n: int) -> range:
    return range(n) if isinstance(index, slice) else range(index, index + 1)


@dataclass
class _Row:
    """One T row under construction: a shared dense vector (or none = zeros) plus point edits."""

    dense: np.ndarray | None
    edits: dict[int, float] = field(default_factory=dict)
    line: int = 0


class _Transitions:
    """T under construction, kept sparse: a default per action plus explicitly written rows."""

    def __init__(self, num_actions: int, num_states: int):
        self.S = num_states
        # Default of every row of an action not written explicitly: ("zero" | "identity" |
        # "uniform" | "matrix", matrix or None, line).
        self.defaults: list[tuple[str, np.ndarray | None, int]] = [("zero", None, 0)] * num_actions
        self.rows: list[dict[int, _Row]] = [{} for _ in range(num_actions)]
        self.uniform = np.full(num_states, 1.0 / num_states)

    def set_default(self, actions: range, kind: str, matrix: np.ndarray | None, line: int) -> None:
        for a in actions:
            self.defaults[a] = (kind, matrix, line)
            self.rows[a] = {}

    def set_rows(self, actions: range, states: range, dense: np.ndarray, line: int) -> None:
        for a in actions:
            rows = self.rows[a]
            for s in states:
                rows[s] = _Row(dense, {}, line)

    def _row(self, a: int, s: int) -> _Row:
        row = self.rows[a].get(s)
        if row is None:
            kind, matrix, line = self.defaults[a]
            if kind == "identity":
                row = _Row(None, {s: 1.0}, line)
            elif kind == "uniform":
                row = _Row(self.uniform, {}, line)
            elif kind == "matrix":
                row = _Row(matrix[s], {}, line)
            else:
                row = _Row(None, {}, line)
            self.rows[a][s] = row
        return row

    def set_entry(self, actions: range, states: range, target: Index, p: float, line: int) -> None:
        for a in actions:
            for s in states:
                row = self._row(a, s)
                if isinstance(target, slice):
                    row.dense, row.edits = np.full(self.S, p), {}
                else:
                    row.edits[target] = p
                row.line = line

    def finish(self) -> tuple[list[tuple[np.ndarray, np.ndarray, np.ndarray]], np.ndarray]:
        """Per action (row, col, value) triplets of the nonzeros; the (A, S) last-write lines."""
        S = self.S
        lines = np.zeros((len(self.defaults), S), dtype=np.int64)
        triplets = []
        for a, (kind, matrix, line) in enumerate(self.defaults):
            written = self.rows[a]
            plain = np.setdiff1d(np.arange(S), np.fromiter(written, np.int64, len(written)))
            lines[a, plain] = line
            if kind == "identity":
                parts = [(plain, plain, np.ones(plain.size))]
            elif kind in ("uniform", "matrix"):
                block = np.broadcast_to(self.uniform, (S, S)) if kind == "uniform" else matrix
                r, c = np.nonzero(block[plain])
                parts = [(plain[r], c, block[plain[r], c])]
            else:
                parts = []
            for s, row in written.items():
                lines[a, s] = row.line
                values = np.zeros(S) if row.dense is None else row.dense.copy()
                if row.edits:
                    values[list(row.edits)] = list(row.edits.values())
                cols = np.flatnonzero(values)
                parts.append((np.full(cols.size, s), cols, values[cols]))
            if parts:
                triplets.append(tuple(np.concatenate(x) for x in zip(*parts)))
            else:
                triplets.append((np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0)))
        return triplets, lines


class _Rewards:
    """R under construction: dense (A, S, O) base plus (a, s) -> {s': row over o} overrides.

    Override rows are never modified in place (they may be shared), only replaced.
    """

    def __init__(self, num_actions: int, num_states: int, num_observations: int):
        self.base = np.zeros((num_actions, num_states, num_observations))
        self.overrides: dict[tuple[int, int], dict[int, np.ndarray]] = {}

    def _blocks(self, a: Index, s: Index) -> list[tuple[int, int]]:
        """The (a, s) blocks with overrides that the index pair covers."""
        if not isinstance(a, slice) and not isinstance(s, slice):
            return [(a, s)] if (a, s) in self.overrides else []
        return [
            key
            for key in self.overrides
            if (isinstance(a, slice) or key[0] == a) and (isinstance(s, slice) or key[1] == s)
        ]

    def _pairs(self, a: Index, s: Index) -> list[tuple[int, int]]:
        A, S, _ = self.base.shape
        return [(i, j) for i in _span(a, A) for j in _span(s, S)]

    def set_all_next(self, a: Index, s: Index, o: Index, value: np.ndarray | float) -> None:
        """R[a, s, every s', o] = value."""
        self.base[a, s, o] = value
        for key in self._blocks(a, s):
            if isinstance(o, slice):
                del self.overrides[key]
            else:
                for t, row in self.overrides[key].items():
                    row = row.copy()
                    row[o] = value
                    self.overrides[key][t] = row

    def set_next(self, a: Index, s: Index, t: int, o: Index, value: np.ndarray | float) -> None:
        """R[a, s, t, o] = value for one next state t."""
        for key in self._pairs(a, s):
            block = self.overrides.setdefault(key, {})
            row = block.get(t, self.base[key]).copy()
            row[o] = value
            block[t] = row

    def set_matrix(self, a: Index, s: Index, matrix: np.ndarray) -> None:
        """R[a, s, :, :] = matrix (S x O)."""
        if (matrix == matrix[0]).all():
            self.set_all_next(a, s, ALL, matrix[0])
            return
        rows = dict(enumerate(matrix))
        for key in self._pairs(a, s):
            self.overrides[key] = dict(rows)

    def finish(self) -> RewardTable:
        flat = {
            (a, s, t): row for (a, s), block in self.overrides.items() for t, row in block.items()
        }
        return RewardTable(self.base, flat)


class _Parser:
    def __init__(self, text: str, source: str):
        self.source = source
        self.tokens = _tokenize(text, source)
        self.pos = 0
        self.discount: float | None = None
        self.values: str | None = None
        self.names: dict[str, list[str] | None] = {}
        self.counts: dict[str, int] = {}
        self.lookup: dict[str, dict[str, int]] = {}
        self.start: np.ndarray | None = None
        self.structure_started = False
        self.entries_seen = False
        #: (line, what was renormalised), warned about once the whole file is known to load.
        self.renormalised: list[tuple[int, str]] = []

    # --- token helpers ----------------------------------------------------------------------

    def error(self, line: int, problem: str) -> PomdpFormatError:
        return PomdpFormatError(self.source, line, problem)

    def check_sums(
        self,
        sums: np.ndarray,
        what: str,
        lines: np.ndarray,
        describe: Callable[[tuple[int, ...]], str],
    ) -> np.ndarray:
        """Which of the probability ``sums`` need renormalising; raises for any beyond tolerance.

        ``lines`` gives each sum's line (0: never written, reported at the last line),
        ``describe(index)`` names the row, e.g. "row of T for action 'a' state 's'", and ``what``
        the rows in the plural. Rows to renormalise are noted for the warning: the first of them
        and how many more there are.
        """
        off = np.abs(sums - 1.0)
        last_line = self.tokens[-2].line if len(self.tokens) > 1 else 1
        bad = np.argwhere(off > ROUNDING_TOL)
        if bad.size:
            index = tuple(bad[0])
            raise self.error(
                int(lines[index]) or last_line,
                f"{describe(index)} sums to {sums[index]:.9g}, not 1",
            )
        fix = off > ROW_SUM_TOL
        found = np.argwhere(fix)
        if found.size:
            index = tuple(found[0])
            more = f", as were {len(found) - 1} more {what}" if len(found) > 1 else ""
            note = f"{describe(index)} sums to {sums[index]:.9g}; renormalised to 1{more}"
            self.renormalised.append((int(lines[index]) or last_line, note))
        return fix

    def peek(self, offset: int = 0) -> _Token:
        return self.tokens[min(self.pos + offset, len(self.tokens) - 1)]

    def take(self) -> _Token:
        token = self.peek()
        self.pos += 1
        return token

    def at_statement(self) -> bool:
        token, after = self.peek(), self.peek(1)
        if token.kind != "name":
            return False
        return (token.text in _STATEMENTS and after.kind == "colon") or (
            token.text == "start" and after.text in ("include", "exclude")
        )

    def rest(self) -> list[_Token]:
        """The value tokens up to the next statement (values may span lines)."""
        out = []
        while self.peek().kind != "end" and not self.at_statement():
            out.append(self.take())
        return out

    def expect_colon(self, after: _Token) -> None:
        token = self.take()
        if token.kind != "colon":
            raise self.error(token.line, f"expected ':' after {after.text!r}, found {token.text!r}")

    def number(self, token: _Token) -> float:
        if token.kind != "number":
            raise self.error(token.line, f"expected a number, found {token.text!r}")
        return float(token.text)

    def probability(self, token: _Token) -> float:
        p = self.number(token)
        if not 0.0 <= p <= 1.0 + ROW_SUM_TOL:
            raise self.error(token.line, f"probability {token.text} is outside [0, 1]")
        return p

    def numbers(
        self, tokens: list[_Token], count: int, what: str, line: int, probabilities: bool
    ) -> np.ndarray:
        if len(tokens) != count:
            raise self.error(
                line, f"wrong number of entries for {what}: expected {count}, got {len(tokens)}"
            )
        convert = self.probability if probabilities else self.number
        return np.array([convert(t) for t in tokens], dtype=np.float64)

    def index(self, kind: str, token: _Token) -> Index:
        """Resolve a state/action/observation token: integer, declared name or '*'."""
        n = self.counts[kind]
        if token.kind == "star":
            return ALL
        if token.kind == "number" and _INTEGER.fullmatch(token.text):
            i = int(token.text)
            if i >= n:
                raise self.error(
                    token.line, f"{kind} index {i} out of range (there are {n} {kind}s)"
                )
            return i
        if token.kind == "name":
            if token.text in self.lookup[kind]:
                return self.lookup[kind][token.text]
            raise self.error(token.line, f"unknown {kind} name {token.text!r}")
        raise self.error(token.line, f"expected a {kind} name, index or '*', found {token.text!r}")

    def span(self, kind: str, index: Index) -> range:
        return _span(index, self.counts[kind])

    def label(self, kind: str, i: int) -> str:
        names = self.names[kind]
        return repr(names[i]) if names is not None else str(i)

    # --- statements -------------------------------------------------------------------------

    def parse(self) -> TabularModel:
        while self.peek().kind != "end":
            token = self.peek()
            if not self.at_statement():
                if token.kind == "name" and token.text in _STATEMENTS:
                    raise self.error(
                        token.line,
                        f"expected ':' after {token.text!r}, found {self.peek(1).text!r}",
                    )
                raise self.error(
                    token.line,
                    f"expected a statement (discount:, values:, states:, "
                    f"actions:, observations:, start:, T:, O:, R:), "
                    f"found {token.text!r}",
                )
            self.take()
            if token.text in _PREAMBLE:
                self.preamble(token)
            else:
                self.begin_body(token)
                if token.text == "start":
                    self.start_statement(token)
                else:
                    self.structure(token)
        if not self.structure_started:
            self.begin_body(self.peek())
        return self.build()

    def preamble(self, key: _Token) -> None:
        if self.structure_started:
            raise self.error(
                key.line, f"{key.text!r} must come before start: and the T/O/R entries"
            )
        self.expect_colon(key)
        values = self.rest()
        declared = (
            self.discount is not None
            if key.text == "discount"
            else self.values is not None
            if key.text == "values"
            else _KIND_OF[key.text] in self.counts
        )
        if declared:
            raise self.error(key.line, f"{key.text!r} is declared twice")
        if key.text == "discount":
            if len(values) != 1:
                raise self.error(key.line, "discount: needs exactly one number")
            self.discount = self.number(values[0])
            if not 0.0 <= self.discount <= 1.0:
                raise self.error(key.line, f"discount {self.discount} is outside [0, 1]")
        elif key.text == "values":
            word = " ".join(t.text for t in values)
            if word in ("cost", "costs"):
                raise self.error(key.line, "values: cost is not supported (only values: reward)")
            if word not in ("reward", "rewards"):
                raise self.error(key.line, f"values: must be 'reward', found {word!r}")
            self.values = "reward"
        else:
            self.declare(_KIND_OF[key.text], key, values)

    def declare(self, kind: str, key: _Token, values: list[_Token]) -> None:
        if len(values) == 1 and values[0].kind == "number":
            if not _INTEGER.fullmatch(values[0].text) or int(values[0].text) < 1:
                raise self.error(
                    key.line,
                    f"{key.text}: needs a positive count or a list of "
                    f"names, found {values[0].text!r}",
                )
            self.counts[kind], self.names[kind], self.lookup[kind] = int(values[0].text), None, {}
            return
        if not values:
            raise self.error(key.line, f"{key.text}: needs a count or a list of names")
        names: list[str] = []
        lookup: dict[str, int] = {}
        for token in values:
            if token.kind != "name":
                raise self.error(token.line, f"expected a {kind} name, found {token.text!r}")
            if token.text in _RESERVED:
                raise self.error(token.line, f"{kind} name {token.text!r} is a reserved word")
            if token.text in lookup:
                raise self.error(token.line, f"{kind} name {token.text!r} is declared twice")
            lookup[token.text] = len(names)
            names.append(token.text)
        self.counts[kind], self.names[kind], self.lookup[kind] = len(names), names, lookup

    def begin_body(self, token: _Token) -> None:
        if self.structure_started:
            return
        for key, kind in _KIND_OF.items():
            if kind not in self.counts:
                raise self.error(token.line, f"{key}: must be declared before {token.text!r}")
        self.structure_started = True
        S, A, O = self.counts["state"], self.counts["action"], self.counts["observation"]
        self.T = _Transitions(A, S)
        self.reset = np.zeros((A, S), dtype=bool)
        self.O = np.zeros((A, S, O))
        self.O_lines = np.zeros((A, S), dtype=np.int64)
        self.R = _Rewards(A, S, O)

    def start_statement(self, key: _Token) -> None:
        if self.start is not None:
            raise self.error(key.line, "start is declared twice")
        if self.entries_seen:
            raise self.error(key.line, "start must come before the T/O/R entries")
        S = self.counts["state"]
        mode = self.take().text if self.peek().kind == "name" else None
        self.expect_colon(key)
        values = self.rest()
        if mode in ("include", "exclude"):
            if not values:
                raise self.error(key.line, f"start {mode}: needs at least one state")
            chosen = np.zeros(S, dtype=bool)
            for token in values:
                chosen[self.index("state", token)] = True
            support = chosen if mode == "include" else ~chosen
            if not support.any():
                raise self.error(key.line, "start exclude: excludes every state")
            self.start = support / support.sum()
        elif len(values) == 1 and values[0].text == "uniform":
            self.start = np.full(S, 1.0 / S)
        elif len(values) == 1 and (values[0].kind == "name" or _INTEGER.fullmatch(values[0].text)):
            self.start = np.zeros(S)
            self.start[self.index("state", values[0])] = 1.0
        else:
            start = self.numbers(values, S, "the start distribution", key.line, probabilities=True)
            total = start.sum()
            if self.check_sums(
                np.array([total]), "", np.array([key.line]), lambda _: "start distribution"
            )[0]:
                start /= total
            self.start = start

    def structure(self, key: _Token) -> None:
        self.entries_seen = True
        self.expect_colon(key)
        kinds = {
            "T": ("action", "state", "state"),
            "O": ("action", "state", "observation"),
            "R": ("action", "state", "state", "observation"),
        }[key.text]
        indices = [self.index(kinds[0], self.take())]
        while self.peek().kind == "colon" and len(indices) < len(kinds):
            self.take()
            indices.append(self.index(kinds[len(indices)], self.take()))
        values = self.rest()
        if not values:
            raise self.error(key.line, f"{key.text} entry has no values")
        getattr(self, f"entry_{key.text}")(key.line, indices, values)

    def keyword(self, values: list[_Token]) -> str | None:
        if len(values) == 1 and values[0].text in ("uniform", "identity", "reset"):
            return values[0].text
        return None

    def entry_T(self, line: int, idx: list[Index], values: list[_Token]) -> None:
        S = self.counts["state"]
        actions = self.span("action", idx[0])
        word = self.keyword(values)
        if len(idx) == 1:
            if word == "identity":
                self.T.set_default(actions, "identity", None, line)
            elif word == "uniform":
                self.T.set_default(actions, "uniform", None, line)
            elif word == "reset":
                raise self.error(line, "reset needs an action and a state (T: a : s reset)")
            else:
                matrix = self.numbers(values, S * S, f"a {S} x {S} T matrix", line, True)
                self.T.set_default(actions, "matrix", matrix.reshape(S, S), line)
        elif len(idx) == 2:
            states = self.span("state", idx[1])
            if word == "uniform":
                self.T.set_rows(actions, states, self.T.uniform, line)
            elif word == "reset":
                start = self.start if self.start is not None else np.full(S, 1.0 / S)
                self.T.set_rows(actions, states, start, line)
                self.reset[idx[0], idx[1]] = True
            elif word == "identity":
                raise self.error(line, "identity applies to a whole action (T: a identity)")
            else:
                row = self.numbers(values, S, f"a row of T ({S} states)", line, True)
                self.T.set_rows(actions, states, row, line)
        else:
            p = self.numbers(values, 1, "T: a : s : s' (one probability)", line, True)[0]
            self.T.set_entry(actions, self.span("state", idx[1]), idx[2], p, line)

    def entry_O(self, line: int, idx: list[Index], values: list[_Token]) -> None:
        S, O = self.counts["state"], self.counts["observation"]
        word = self.keyword(values)
        if word in ("identity", "reset"):
            raise self.error(line, f"{word} is not a valid O entry")
        if len(idx) == 1:
            value = (
                1.0 / O
                if word == "uniform"
                else self.numbers(values, S * O, f"a {S} x {O} O matrix", line, True).reshape(S, O)
            )
            self.O[idx[0]] = value
            self.O_lines[idx[0]] = line
        elif len(idx) == 2:
            value = (
                1.0 / O
                if word == "uniform"
                else self.numbers(values, O, f"a row of O ({O} observations)", line, True)
            )
            self.O[idx[0], idx[1]] = value
            self.O_lines[idx[0], idx[1]] = line
        else:
            self.O[idx[0], idx[1], idx[2]] = self.numbers(
                values, 1, "O: a : s' : o (one probability)", line, True
            )[0]
            self.O_lines[idx[0], idx[1]] = line

    def entry_R(self, line: int, idx: list[Index], values: list[_Token]) -> None:
        S, O = self.counts["state"], self.counts["observation"]
        if len(idx) < 2:
            raise self.error(line, "R entry needs at least an action and a state (R: a : s ...)")
        if len(idx) == 2:
            matrix = self.numbers(values, S * O, f"a {S} x {O} R matrix", line, False)
            self.R.set_matrix(idx[0], idx[1], matrix.reshape(S, O))
            return
        if len(idx) == 3:
            value: np.ndarray | float = self.numbers(
                values, O, f"a row of R ({O} observations)", line, False
            )
            o: Index = ALL
        else:
            value = self.numbers(values, 1, "R: a : s : s' : o (one value)", line, False)[0]
            o = idx[3]
        if isinstance(idx[2], slice):
            self.R.set_all_next(idx[0], idx[1], o, value)
        else:
            self.R.set_next(idx[0], idx[1], idx[2], o, value)

    def build(self) -> TabularModel:
        S = self.counts["state"]
        triplets, T_lines = self.T.finish()
        # One (A, S) table of row sums, so that one warning covers the rounded rows of all actions.
        T_sums = np.stack(
            [np.bincount(rows, weights=vals, minlength=S) for rows, _, vals in triplets]
        )
        fix = self.check_sums(
            T_sums,
            "rows of T",
            T_lines,
            lambda i: (
                f"row of T for action {self.label('action', i[0])} "
                f"state {self.label('state', i[1])}"
            ),
        )
        for a, (rows, _, vals) in enumerate(triplets):
            # Rows kept as written are divided by exactly 1.0, which changes no bit.
            vals /= np.where(fix[a], T_sums[a], 1.0)[rows]
        O_sums = self.O.sum(axis=-1)
        fix = self.check_sums(
            O_sums,
            "rows of O",
            self.O_lines,
            lambda i: (
                f"row of O for action {self.label('action', i[0])} "
                f"next state {self.label('state', i[1])}"
            ),
        )
        self.O[fix] /= O_sums[fix][:, None]
        # Only now is the file known to load, so no warning precedes an error.
        for line, what in self.renormalised:
            warnings.warn(
                f"{self.source}, line {line}: {what} (a sum within {ROUNDING_TOL:g} of 1 "
                f"is taken for rounded probabilities)",
                PomdpRoundingWarning,
                stacklevel=2,
            )
        T = [sp.csr_matrix((vals, (rows, cols)), shape=(S, S)) for rows, cols, vals in triplets]
        return TabularModel(
            T,
            self.O,
            self.R.finish(),
            self.start if self.start is not None else np.full(S, 1.0 / S),
            self.reset,
            state_names=self.names["state"],
            action_names=self.names["action"],
            observation_names=self.names["observation"],
            discount=self.discount,
        )


def parse_pomdp(text: str, source: str = "<text>") -> TabularModel:
    """Parse ``.pomdp`` text; ``source`` names it in error messages."""
    return _Parser(text, source).parse()


def load_pomdp(path: str | Path) -> TabularModel:
    """Read a ``.pomdp`` file into a :class:`~envs.tabular.TabularModel`.

    Raises :class:`PomdpFormatError` (a ValueError) naming the file, the 1-based line and the
    problem.
    """
    path = Path(path)
    return parse_pomdp(path.read_text(), path.name)
