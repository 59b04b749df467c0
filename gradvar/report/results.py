"""Finding and loading what `gradvar train`, `gradvar measure` and `gradvar sweep` wrote.

A results folder may hold, at any depth:

* train run dirs: ``config.json`` + ``metrics.parquet`` (and ``gradients.parquet`` with
  ``--log-gradients``);
* measure output dirs: ``config.json`` + ``summary.parquet`` + ``verdict.json`` (with
  ``decomposition.parquet`` and ``estimates.parquet``);
* a sweep's hive-partitioned dataset ``dataset/{metrics,measure}/env=E/agent=A/seed=S/*.parquet``.
  A sweep also writes each job as a normal run dir, which walking finds; dataset rows are used
  only for (env, agent, seed, job) that no run dir or measure dir already covers;
* a sweep export (``gradvar sweep export``): ``curves.parquet`` + ``runs.csv``, its binned
  training rows and whole evaluation rows read as metrics rows of the jobs that neither a run
  dir nor the dataset covers (what learning curves and final returns need).

Everything is returned as tidy DataFrames with ``env``, ``agent``, ``seed`` and ``variant``
columns. ``variant`` is the agent plus the config fields that differ between the runs of one
env and agent (``"asym-ac (actor_lr=0.001)"``), so runs of different configs are never averaged
as if they were seeds. Nothing is recomputed: the numbers are those in the files.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Iterable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

# notebook parameters give lists as comma-separated strings; "" means no filter
from envs import optimal_return
from envs.errors import GradvarError
from gradvar.choices import split_list
from gradvar.measure.stats import log_t_interval, t_half_width
from gradvar.measure.training_log import FILE_NAME as GRADIENTS_FILE
from gradvar.measure.training_log import binned as binned_gradients
from gradvar.measure.verdict import conclusions
from gradvar.report.solve import solve
from gradvar.sweep import env_label, load_dataset
from gradvar.sweep.dataset import EXPORT_CURVES, EXPORT_GRADIENTS, EXPORT_RUNS, EXPORT_SOLVES

#: Config fields that do not change what a run learns: never part of a variant label.
_NOT_VARIANT = {
    "seed",
    "threads",
    "device",
    "lockstep",
    "tensorboard",
    "package_version",
    "source_commit",
    "checkpoint_every",
    "milestones",
    "eval_every",
    "eval_episodes",
    "log_gradients",
    "log_gradients_ref_every",
    "log_gradients_ref_episodes",
}
#: Folders never searched for results: bulky ones that hold none.
_SKIP_DIRS = {"checkpoints", "tb", "__pycache__"}
_DATASET = "dataset"
#: Top-level folders not searched: the sweep dataset (read apart) and the executed studies.
STUDIES_SUBDIR = "studies"
_SKIP_AT_ROOT = {_DATASET, STUDIES_SUBDIR}


class ResultsError(ValueError, GradvarError):
    """A results folder that lacks what was asked for (the message says what it has)."""


@dataclass(frozen=True)
class Run:
    """One training run: a `gradvar train` dir, or a sweep job seen only in the dataset."""

    path: Path
    env: str
    agent: str
    seed: int
    config: dict[str, Any]
    finished: bool
    job_id: str | None = None
    """Set for runs read from a sweep dataset (``path`` is then the dataset partition)."""

    @property
    def key(self) -> tuple[str, str, int]:
        """(env, agent, seed): what a sweep dataset partition is named by."""
        return (self.env, self.agent, self.seed)


@dataclass(frozen=True)
class Measurement:
    """One `gradvar measure` output dir (or a sweep job's measure rows in the dataset)."""

    path: Path
    env: str
    agent: str
    seed: int
    config: dict[str, Any]
    verdict: dict[str, Any]
    job_id: str | None = None

    @property
    def key(self) -> tuple[str, str, int]:
        """(env, agent, seed): what a sweep dataset partition is named by."""
        return (self.env, self.agent, self.seed)


@dataclass
class Results:
    """Everything found under one results folder (see the module doc)."""

    root: Path
    runs: list[Run] = field(default_factory=list)
    measurements: list[Measurement] = field(default_factory=list)
    dataset_metrics: pd.DataFrame | None = None
    """Metrics rows of sweep jobs that have no run dir (with env, agent, seed, job_id)."""
    dataset_measure: pd.DataFrame | None = None
    """Measure summary rows of sweep jobs that have no measure dir."""
    exports: list[Path] = field(default_factory=list)
    """Sweep export folders (``gradvar sweep export``) found under the root."""

    # --- what is there --------------------------------------------------------------------------

    @property
    def envs(self) -> list[str]:
        """Every env with a run or a measurement, sorted."""
        return sorted({r.env for r in self.runs} | {m.env for m in self.measurements})

    @property
    def agents(self) -> list[str]:
        """Every agent with a run or a measurement, sorted."""
        return sorted({r.agent for r in self.runs} | {m.agent for m in self.measurements})

    def describe(self) -> str:
        """One line on what the folder holds (for error messages)."""
        if not self.runs and not self.measurements:
            return "nothing"
        parts = [f"{len(self.runs)} run(s)", f"{len(self.measurements)} measurement(s)"]
        return (
            ", ".join(parts) + f" of env(s) {', '.join(self.envs)} and agent(s) "
            f"{', '.join(self.agents)}"
        )

    def select(
        self, envs: str | Iterable[str] | None = None, agents: str | Iterable[str] | None = None
    ) -> Results:
        """The runs and measurements of the given envs and agents ("" or None: all).

        Raises :class:`ResultsError` when an asked-for env or agent has nothing here, naming
        what does exist.
        """
        want_envs, want_agents = split_list(envs), split_list(agents)
        for kind, wanted, have in (
            ("env", want_envs, self.envs),
            ("agent", want_agents, self.agents),
        ):
            missing = [w for w in wanted if w not in have]
            if missing:
                raise ResultsError(
                    f"no results for {kind}(s) {', '.join(missing)} under {self.root}; it holds "
                    f"{self.describe()}"
                )

        def keep(env: str, agent: str) -> bool:
            return (not want_envs or env in want_envs) and (not want_agents or agent in want_agents)

        def rows(frame: pd.DataFrame | None) -> pd.DataFrame | None:
            if frame is None:
                return None
            return frame[[keep(e, a) for e, a in zip(frame["env"], frame["agent"])]]

        return replace(
            self,
            runs=[r for r in self.runs if keep(r.env, r.agent)],
            measurements=[m for m in self.measurements if keep(m.env, m.agent)],
            dataset_metrics=rows(self.dataset_metrics),
            dataset_measure=rows(self.dataset_measure),
        )

    # --- tidy tables ----------------------------------------------------------------------------

    def variants(self) -> dict[Path, str]:
        """Run path -> variant label (module doc)."""
        labels = differing_fields([(r.env, r.agent, r.config) for r in self.runs])
        return {
            r.path: f"{r.agent} ({extra})" if extra else r.agent
            for r, extra in zip(self.runs, labels)
        }

    def _run_columns(self, run: Run, variants: dict[Path, str]) -> dict[str, Any]:
        return {
            "env": run.env,
            "agent": run.agent,
            "seed": run.seed,
            "variant": variants[run.path],
            "run": self.relative(run.path),
        }

    def relative(self, path: Path) -> str:
        """``path`` relative to the results folder (as it is when outside it; the folder
        itself by its name, since a label "." says nothing)."""
        if path == self.root:
            return self.root.name
        try:
            return str(path.relative_to(self.root))
        except ValueError:
            return str(path)

    def metrics(self) -> pd.DataFrame:
        """Every run's ``metrics.parquet`` rows, with env, agent, seed, variant and run."""
        variants = self.variants()
        frames = []
        for run in self.runs:
            if run.job_id is not None:
                continue
            frame = pd.read_parquet(run.path / "metrics.parquet")
            frames.append(frame.assign(**self._run_columns(run, variants)))
        if self.dataset_metrics is not None and len(self.dataset_metrics):
            ds = self.dataset_metrics.copy()
            ds["variant"] = ds["agent"]
            ds["run"] = "dataset:" + ds["job_id"].astype(str)
            frames.append(ds)
        if not frames:
            raise ResultsError(
                f"no training runs (config.json + metrics.parquet) under "
                f"{self.root}; it holds {self.describe()}"
            )
        return pd.concat(frames, ignore_index=True)

    def solves(self) -> pd.DataFrame:
        """One row per run with its solve figures (:func:`gradvar.report.solve.solve`): computed
        from the full metrics of every run dir, read from an export's ``solves.csv`` for the
        runs that only an export holds (their curves are binned). Columns as ``solves.csv``'s:
        env, agent, seed, threshold, steps, window_first, largest_drop, final_window, budget.
        Envs without a positive optimum, and sweep jobs seen only in a dataset, have no row."""
        rows, covered = [], set()
        for run in self.runs:
            optimum = optimal_return(run.env) if run.job_id is None else None
            if not optimum:
                continue
            metrics = pd.read_parquet(run.path / "metrics.parquet")
            found = solve(metrics, optimum, int(run.config.get("eval_episodes", 0)))
            rows.append(
                {
                    "env": run.env,
                    "agent": run.agent,
                    "seed": run.seed,
                    **found.__dict__,
                    "budget": int(run.config.get("steps", 0)),
                }
            )
            covered.add(run.key)
        frames = ([pd.DataFrame(rows)] if rows else []) + self._export_rows(EXPORT_SOLVES, covered)
        if not frames:
            return pd.DataFrame()
        frame = pd.concat(frames, ignore_index=True)
        frame = frame.drop_duplicates(["env", "agent", "seed"], keep="first")
        return frame.sort_values(["env", "agent", "seed"], kind="stable").reset_index(drop=True)

    def gradients(self) -> pd.DataFrame:
        """The HOPG and SHPG logs of every run trained with ``log_gradients``, binned by env
        steps (:func:`gradvar.measure.training_log.binned`: ``kind`` "train" bins and "ref"
        rows), with env, agent, seed, variant and run: each run dir's ``gradients.parquet``
        binned here, and an export's ``gradients.parquet`` (binned when exported) for the runs
        that only an export holds. Empty when no run logged gradients."""
        variants = self.variants()
        frames, covered = [], set()
        for r in self.runs:
            if r.job_id is None and (r.path / GRADIENTS_FILE).exists():
                logged = binned_gradients(pd.read_parquet(r.path / GRADIENTS_FILE))
                frames.append(logged.assign(**self._run_columns(r, variants)))
                covered.add(r.key)
        for table in self._export_rows(EXPORT_GRADIENTS, covered):
            frames.append(
                table.assign(variant=table["agent"], run="dataset:" + table["job_id"].astype(str))
            )
        frames = [f for f in frames if len(f)]
        return pd.concat(frames, ignore_index=True) if frames else pd.DataFrame()

    def _export_rows(self, name: str, covered: set[tuple[str, str, int]]) -> list[pd.DataFrame]:
        """Each export's file ``name`` (parquet or CSV), the rows of the runs that only an
        export holds (they are among self.runs as dataset runs unless select() left them out)
        and that ``covered`` lacks; a run in several exports is read from the first."""
        wanted = {r.key for r in self.runs if r.job_id is not None}
        seen, frames = set(covered), []
        for folder in self.exports:
            path = folder / name
            if not path.exists():
                continue
            table = pd.read_parquet(path) if path.suffix == ".parquet" else pd.read_csv(path)
            keys = list(zip(table["env"], table["agent"], table["seed"]))
            table = table[[k in wanted and k not in seen for k in keys]]
            seen |= set(zip(table["env"], table["agent"], table["seed"]))
            frames.append(table)
        return frames

    def logs_gradients(self) -> bool:
        """Whether any run here was trained with ``log_gradients`` (a run dir's log or an
        export's binned one)."""
        return any(
            r.job_id is None and (r.path / GRADIENTS_FILE).exists() for r in self.runs
        ) or any((folder / EXPORT_GRADIENTS).exists() for folder in self.exports)

    def _measure_frame(self, name: str) -> pd.DataFrame:
        frames = []
        for m in self.measurements:
            if m.job_id is not None or not (m.path / f"{name}.parquet").exists():
                continue
            frame = pd.read_parquet(m.path / f"{name}.parquet")
            frames.append(
                frame.assign(
                    env=m.env,
                    agent=m.agent,
                    seed=m.seed,
                    measurement=self.relative(m.path),
                    critics=m.config.get("measure", {}).get("critics"),
                )
            )
        return pd.concat(frames, ignore_index=True) if frames else pd.DataFrame()

    def summary(self) -> pd.DataFrame:
        """Every measurement's ``summary.parquet`` (plus sweep dataset rows without a dir)."""
        frame = self._measure_frame("summary")
        if self.dataset_measure is not None and len(self.dataset_measure):
            ds = self.dataset_measure.assign(
                measurement="dataset:" + self.dataset_measure["job_id"].astype(str)
            )
            frame = pd.concat([frame, ds], ignore_index=True)
        return frame

    def decomposition(self) -> pd.DataFrame:
        """Every measurement's ``decomposition.parquet`` rows."""
        return self._measure_frame("decomposition")

    def measured(
        self, checkpoints: str | Iterable[str] = "", estimators: str | Iterable[str] = ""
    ) -> tuple[pd.DataFrame, pd.DataFrame, pd.DataFrame]:
        """(summary, decomposition, verdicts) restricted to the given checkpoint env steps and
        estimators ("": all); one that was not measured raises :class:`ResultsError`."""
        summary, decomposition, verdicts = self.summary(), self.decomposition(), self.verdicts()
        try:
            steps = [int(s) for s in split_list(checkpoints)]
        except ValueError:
            raise ResultsError(
                f"checkpoints must be env steps, comma-separated, got {checkpoints!r}"
            ) from None
        names = list(split_list(estimators))
        if (steps or names) and summary.empty:
            raise ResultsError(
                f"no measurements under {self.root} to select checkpoints or "
                f"estimators from; it holds {self.describe()}"
            )
        for col, wanted, what in (
            ("checkpoint_steps", steps, "checkpoint(s) at env steps"),
            ("estimator", names, "estimator(s)"),
        ):
            missing = sorted(set(wanted) - set(summary[col])) if wanted else []
            if missing:
                raise ResultsError(
                    f"no measured {what} {', '.join(map(str, missing))}; "
                    f"measured: {', '.join(map(str, sorted(set(summary[col]))))}"
                )
        if steps:
            summary = summary[summary["checkpoint_steps"].isin(steps)]
            decomposition = decomposition[decomposition["checkpoint_steps"].isin(steps)]
            verdicts = verdicts[verdicts["checkpoint_steps"].isin(steps)]
        if names:
            summary = summary[summary["estimator"].isin(names)]
        return summary, decomposition, verdicts

    def verdicts(self) -> pd.DataFrame:
        """One row per measured checkpoint: the verdict with learned and with oracle critics."""
        rows, run_configs = [], []
        # the training stage is a checkpoint's env steps over the run's budget: the largest in
        # the configs of the run's measured checkpoints, in this measurement or another of the
        # same run, since a run extended with --resume --steps records the larger budget only
        # in its later checkpoints (a sweep measures each checkpoint on its own)
        budgets: dict[str, int] = {}
        for m in self.measurements:
            run, largest = _measured_run_of(m), _largest_budget(m)
            budgets[run] = max(budgets.get(run, 0), largest)
        for m in self.measurements:
            budget = budgets[_measured_run_of(m)]
            settings = m.config.get("measure", {})
            run_config = (m.config.get("runs") or [{}])[0]
            for c, form in _checkpoint_forms(m.verdict.get("checkpoints", []), settings):
                row = {
                    "env": m.env,
                    "agent": m.agent,
                    "seed": m.seed,
                    "measurement": self.relative(m.path),
                    "critics": settings.get("critics"),
                    "unit": settings.get("unit", "episodes"),
                    "form": form,
                    "setting": setting_label({**settings, "form": form}, run_config),
                    "checkpoint_steps": c["checkpoint_steps"],
                    "budget_steps": budget or None,
                    "stage": round(c["checkpoint_steps"] / budget, 2) if budget else math.nan,
                    "policy_return": c.get("bank_return_mean", math.nan),
                    "ref_split_half_cos": c.get("ref_split_half_cos"),
                }
                for which in ("learned", "oracle"):
                    v = c.get(which) or {}
                    row[f"{which}_variance_ratio"] = v.get(
                        "variance_ratio_shpg_over_hopg", math.nan
                    )
                    row[f"{which}_variance_ratio_lo"] = v.get("variance_ratio_lo", math.nan)
                    row[f"{which}_variance_ratio_hi"] = v.get("variance_ratio_hi", math.nan)
                    row[f"{which}_lower_variance"] = v.get("lower_variance")
                    row[f"{which}_cos_diff"] = v.get("cos_ref_diff_shpg_minus_hopg", math.nan)
                    row[f"{which}_higher_cosine"] = v.get("higher_cosine")
                    for key in ("mse_ratio_shpg_over_hopg", "mse_ratio_lo", "mse_ratio_hi"):
                        row[f"{which}_{key.replace('_shpg_over_hopg', '')}"] = v.get(key, math.nan)
                    row[f"{which}_lower_mse"] = v.get("lower_mse")
                    row[f"{which}_refits"] = v.get("refits", 1 if which == "learned" else None)
                # from the comparisons, not the stored flags and text: verdicts written by
                # earlier versions read with today's rules
                row.update(
                    conclusions(
                        c.get("learned"), c.get("oracle"), c, settings.get("unit", "episodes")
                    )
                )
                rows.append(row)
                run_configs.append(run_config)
        frame = pd.DataFrame(rows)
        if rows:  # the budget is pooled on by itself (budget_steps)
            frame["training"] = differing_fields(
                [(r["env"], r["agent"], cfg) for r, cfg in zip(rows, run_configs)], ignore={"steps"}
            )
        return frame


def _measured_run_of(m: Measurement) -> str:
    """What names the run a measurement measured: its sweep job, else the run folder of its
    checkpoints (``<run>/checkpoints/<file>.pt``), else the measurement itself."""
    job = m.config.get("sweep_job") or m.job_id
    if job:
        return f"job {job}"
    folders = sorted({str(Path(c).parent.parent) for c in m.config.get("checkpoints", [])})
    return f"run {folders[0]}" if len(folders) == 1 else f"measurement {m.path}"


def _largest_budget(m: Measurement) -> int:
    """The largest budget (env steps) in the configs of the checkpoints ``m`` measured."""
    return max((r.get("steps") or 0 for r in m.config.get("runs", [])), default=0)


def _checkpoint_forms(checkpoints: list[dict[str, Any]], settings: dict[str, Any]):
    """(verdict of one checkpoint and form, form) for every form it was measured in: the
    per-form verdicts where there are several (with the checkpoint's own records), else the
    checkpoint's verdict in its one form."""
    for c in checkpoints:
        forms = c.get("forms")
        if not forms:
            yield c, settings.get("form", "q")
            continue
        for form, v in forms.items():
            yield {**c, **v}, form


def differing_fields(
    runs: list[tuple[str, str, dict[str, Any]]], ignore: set[str] | frozenset[str] = frozenset()
) -> list[str]:
    """For each (env, agent, run config): "key=value, ..." of the config fields in which the
    runs of its env and agent differ ("" where none do), leaving out ``_NOT_VARIANT`` and
    ``ignore``."""
    groups: dict[tuple[str, str], list[dict[str, Any]]] = {}
    for env, agent, cfg in runs:
        groups.setdefault((env, agent), []).append(cfg)
    differ = {}
    for key, cfgs in groups.items():
        names = sorted({k for c in cfgs for k in c} - _NOT_VARIANT - {"env", "agent"} - ignore)
        differ[key] = [
            k for k in names if len({json.dumps(c.get(k), sort_keys=True) for c in cfgs}) > 1
        ]
    return [
        ", ".join(f"{k}={_short(cfg.get(k))}" for k in differ[(env, agent)])
        for env, agent, cfg in runs
    ]


def setting_label(measure: dict[str, Any], run: dict[str, Any] | None = None) -> str:
    """The measurement settings that change what a variance ratio estimates (not only its
    precision), as a label: unit, weight form, Q estimator (resolved with ``run``'s config
    where the measurement took the run's, with its n or lambda) and oracle rollouts."""
    run = run or {}
    q = measure.get("q_estimator") or run.get("q_estimator") or "of the run"
    if q == "td-lambda":
        q += f" {run.get('td_lambda', '?')}"
    elif q == "td-n":
        q += f" {run.get('td_n', '?')}"
    label = (
        f"{measure.get('unit', 'episodes')}, form {measure.get('form', 'q')}, Q {q}, "
        f"{measure.get('oracle_rollouts', '?')} oracle rollouts"
    )
    fit = measure.get("fit")
    if measure.get("critics") == "fitted" and isinstance(fit, dict):
        # the critics' fitting budget changes how well they learn, so what the ratio estimates
        label += (
            f", critics fitted {fit.get('updates')} x {fit.get('episodes_per_update')} "
            f"episodes, lr {fit.get('lr')}"
        )
    return label


def _short(value: Any) -> str:
    text = json.dumps(value) if isinstance(value, (list, dict)) else str(value)
    return text if len(text) <= 24 else text[:21] + "..."


def _read_json(path: Path) -> dict[str, Any] | None:
    try:
        data = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError):
        return None  # a file being written, or not ours: not a result
    return data if isinstance(data, dict) else None


def _measured_run(config: dict[str, Any]) -> tuple[str, str, int] | None:
    runs = config.get("runs") or []
    if not runs or not isinstance(runs[0], dict):
        return None
    first = runs[0]
    return env_label(first.get("env", "?")), str(first.get("agent", "?")), int(first.get("seed", 0))


def _walk(root: Path) -> tuple[list[Run], list[Measurement], list[Path]]:
    """Run dirs, measure dirs and sweep exports (``gradvar sweep export``) under ``root``."""
    runs, measurements, exports = [], [], []
    for here, dirs, files in os.walk(root):
        top = Path(here) == root
        dirs[:] = sorted(
            d
            for d in dirs
            if not d.startswith(".") and d not in _SKIP_DIRS and not (top and d in _SKIP_AT_ROOT)
        )
        if EXPORT_CURVES in files and EXPORT_RUNS in files:
            exports.append(Path(here))
        if "config.json" not in files:
            continue
        path = Path(here)
        config = _read_json(path / "config.json")
        if config is None:
            continue
        if "metrics.parquet" in files and "env" in config and "agent" in config:
            runs.append(
                Run(
                    path,
                    env_label(config["env"]),
                    str(config["agent"]),
                    int(config.get("seed", 0)),
                    config,
                    (path / "DONE").exists(),
                )
            )
        if "summary.parquet" in files and "verdict.json" in files:
            who = _measured_run(config)
            verdict = _read_json(path / "verdict.json")
            if who is not None and verdict is not None:
                measurements.append(Measurement(path, *who, config, verdict))
    return runs, measurements, exports


def _exported(exports: list[Path], covered: set[tuple[str, str, int]]) -> pd.DataFrame | None:
    """The binned curves of sweep exports, for (env, agent, seed) no run dir covers: what
    learning curves and final returns read (evaluation rows whole, training rows binned)."""
    frames = [pd.read_parquet(path / EXPORT_CURVES) for path in exports]
    if not frames:
        return None
    frame = pd.concat(frames, ignore_index=True)
    keys = list(zip(frame["env"], frame["agent"], frame["seed"]))
    frame = frame[[k not in covered for k in keys]].reset_index(drop=True)
    return frame if len(frame) else None


def _dataset(root: Path, name: str, covered: set[tuple[str, str, int]]) -> pd.DataFrame | None:
    """A sweep dataset's rows for (env, agent, seed) not ``covered`` by a dir already found."""
    if not (root / _DATASET / name).is_dir():
        return None
    frame = load_dataset(root, name)  # env (already a label), agent: str; seed: int64
    if frame.empty:
        return None
    keys = list(zip(frame["env"], frame["agent"], frame["seed"]))
    frame = frame[[k not in covered for k in keys]].reset_index(drop=True)
    return frame if len(frame) else None


def discover(root: str | os.PathLike) -> Results:
    """Everything under ``root`` (module doc); raises :class:`ResultsError` if it is no folder."""
    root = Path(root).expanduser().resolve()
    if not root.is_dir():
        raise ResultsError(f"results folder {root} does not exist")
    runs, measurements, exports = _walk(root)
    metrics = _dataset(root, "metrics", {r.key for r in runs})
    exported = _exported(exports, {r.key for r in runs})
    if exported is not None and metrics is not None:  # a job in both: its full rows
        exported = exported[~exported["job_id"].isin(set(metrics["job_id"]))]
    if exported is not None and len(exported):
        metrics = exported if metrics is None else pd.concat([metrics, exported], ignore_index=True)
    measure = _dataset(root, "measure", {m.key for m in measurements})
    if metrics is not None:
        for (env, agent, seed, job), _ in metrics.groupby(["env", "agent", "seed", "job_id"]):
            runs.append(
                Run(
                    root / _DATASET / "metrics" / f"env={env}" / f"agent={agent}" / f"seed={seed}",
                    env,
                    agent,
                    int(seed),
                    {},
                    True,
                    str(job),
                )
            )
    if measure is not None:
        for (env, agent, seed, job), _ in measure.groupby(["env", "agent", "seed", "job_id"]):
            measurements.append(
                Measurement(
                    root / _DATASET / "measure" / f"env={env}" / f"agent={agent}" / f"seed={seed}",
                    env,
                    agent,
                    int(seed),
                    {},
                    {},
                    str(job),
                )
            )
    return Results(root, runs, measurements, metrics, measure, exports)


# --- derived tables (pure functions of the loaded rows) -----------------------------------------

#: Learning-curve sources: (metrics kind, column).
CURVE_SOURCES = {
    "train": ("train", "return_mean"),
    "eval_greedy": ("eval", "eval_return_greedy"),
    "eval_sampled": ("eval", "eval_return_sampled"),
}
BANDS = ("sd", "ci95")


def window_mean(x: np.ndarray, y: np.ndarray, width: float) -> np.ndarray:
    """Mean of y over the points with x in (x_i - width, x_i] (x sorted): a trailing smoother."""
    if width <= 0:
        return y
    csum = np.concatenate([[0.0], np.cumsum(y)])
    start = np.searchsorted(x, x - width, side="right")
    end = np.arange(1, len(x) + 1)
    return (csum[end] - csum[start]) / (end - start)


def seed_curves(
    rows: pd.DataFrame, value: str, by: list[str], points: int = 200, smooth: float = 0.02
) -> pd.DataFrame:
    """Mean, sd and 95% t-interval over runs of ``value`` against env steps, per ``by`` group.

    Each run's series is smoothed by a trailing window of ``smooth`` x the group's longest run in
    env steps, then interpolated onto ``points`` env-step values spanning the range that every
    run of the group covers (so each point averages the same runs). ``rows`` needs columns
    ``by``, run, env_steps and ``value``. Columns: ``by``, env_steps, mean, sd, n, ci_lo, ci_hi.
    """
    out = []
    rows = rows[rows[value].notna()]
    for key, group in rows.groupby(by, sort=True):
        runs = [g.sort_values("env_steps", kind="stable") for _, g in group.groupby("run")]
        lo = max(float(g["env_steps"].iloc[0]) for g in runs)
        hi = min(float(g["env_steps"].iloc[-1]) for g in runs)
        width = smooth * max(float(g["env_steps"].iloc[-1]) for g in runs)
        grid = np.linspace(lo, hi, points) if hi > lo else np.array([hi])
        ys = np.stack(
            [
                np.interp(
                    grid,
                    g["env_steps"].to_numpy(float),
                    window_mean(g["env_steps"].to_numpy(float), g[value].to_numpy(float), width),
                )
                for g in runs
            ]
        )
        n = len(runs)
        mean = ys.mean(0)
        sd = ys.std(0, ddof=1) if n > 1 else np.zeros_like(mean)
        half = t_half_width(ys)
        labels = dict(zip(by, key if isinstance(key, tuple) else (key,)))
        out.append(
            pd.DataFrame(
                {
                    **labels,
                    "env_steps": grid,
                    "mean": mean,
                    "sd": sd,
                    "n": n,
                    "ci_lo": mean - half,
                    "ci_hi": mean + half,
                }
            )
        )
    cols = [*by, "env_steps", "mean", "sd", "n", "ci_lo", "ci_hi"]
    return pd.concat(out, ignore_index=True) if out else pd.DataFrame(columns=cols)


def learning_curves(
    metrics: pd.DataFrame, source: str = "train", points: int = 200, smooth: float = 0.02
) -> pd.DataFrame:
    """The undiscounted return over seeds per env and variant (:func:`seed_curves`).

    ``source``: ``train`` (the mean return of each update's episodes), ``eval_greedy`` or
    ``eval_sampled`` (the evaluation rows). Columns: env, variant, env_steps, mean, sd, n,
    ci_lo, ci_hi.
    """
    if source not in CURVE_SOURCES:
        raise ValueError(f"unknown source {source!r}; valid: {', '.join(CURVE_SOURCES)}")
    kind, col = CURVE_SOURCES[source]
    rows = metrics[metrics["kind"] == kind]
    if col not in rows:
        rows = rows.assign(**{col: np.nan})
    return seed_curves(rows, col, ["env", "variant"], points, smooth)


def final_returns(metrics: pd.DataFrame, last: float = 0.1) -> pd.DataFrame:
    """Per env and variant, over runs: the last evaluation's greedy and sampled returns and the
    training return averaged over the last ``last`` fraction of each run's env steps.

    Columns: env, variant, runs, env_steps (the shortest run's), and ``<what>_mean`` /
    ``<what>_sd`` for what in final_greedy, final_sampled, train_last.
    """
    per_run = []
    for (env, variant, run), g in metrics.groupby(["env", "variant", "run"], sort=True):
        evals = g[g["kind"] == "eval"].sort_values("env_steps", kind="stable")
        train = g[g["kind"] == "train"].sort_values("env_steps", kind="stable")
        end = float(g["env_steps"].max())
        tail = train[train["env_steps"] >= (1 - last) * end]
        per_run.append(
            {
                "env": env,
                "variant": variant,
                "run": run,
                "env_steps": end,
                "final_greedy": float(evals["eval_return_greedy"].iloc[-1])
                if len(evals)
                else math.nan,
                "final_sampled": (
                    float(evals["eval_return_sampled"].iloc[-1]) if len(evals) else math.nan
                ),
                "train_last": float(tail["return_mean"].mean()) if len(tail) else math.nan,
            }
        )
    frame = pd.DataFrame(per_run)
    what = ["final_greedy", "final_sampled", "train_last"]
    agg: dict[str, Any] = {"runs": ("run", "count"), "env_steps": ("env_steps", "min")}
    for w in what:
        agg[f"{w}_mean"] = (w, "mean")
        agg[f"{w}_sd"] = (w, "std")
    out = frame.groupby(["env", "variant"], sort=True).agg(**agg).reset_index()
    return out.astype({"env_steps": "int64"})


def critic_errors(decomposition: pd.DataFrame) -> pd.DataFrame:
    """The critics' value errors against the oracle, one row per measured checkpoint and kind.

    Columns: env, agent, seed, measurement, critics (fitted or run), checkpoint_steps, critic
    (``V(h)`` or ``V(h,s)``), mse, lo, hi: the rows ``critic_value_mse_h`` / ``_hs`` of
    ``decomposition.parquet``.
    """
    names = {"critic_value_mse_h": "V(h)", "critic_value_mse_hs": "V(h,s)"}
    cols = ["env", "agent", "seed", "measurement", "critics", "checkpoint_steps"]
    if decomposition.empty:
        return pd.DataFrame(columns=cols + ["critic", "mse", "lo", "hi"])
    rows = decomposition[decomposition["term"].isin(list(names))]
    out = rows[cols].copy()
    out["critic"] = rows["term"].map(names)
    out[["mse", "lo", "hi"]] = rows[["value", "lo", "hi"]].to_numpy()
    return out.sort_values(cols + ["critic"]).reset_index(drop=True)


def critic_losses(metrics: pd.DataFrame) -> pd.DataFrame:
    """The critics' training TD losses by critic kind, from ``metrics.parquet``.

    ``critic_loss`` belongs to the agent's own critic and ``shadow_loss`` to its shadow (trained
    on the same batches, never used by the actor); their kinds follow from the agent. Columns:
    env, variant, run, env_steps, critic (``V(h)``, ``V(h,s)`` or ``V(s)``), role (agent or
    shadow), loss.
    """
    from agents.critics import CRITIC_OF_AGENT, SHADOW_OF

    label = {"h": "V(h)", "hs": "V(h,s)", "s": "V(s)"}
    frames = []
    train = metrics[metrics["kind"] == "train"]
    for agent, rows in train.groupby("agent"):
        kind = CRITIC_OF_AGENT.get(str(agent))
        if kind is None:
            continue
        for col, role, k in (
            ("critic_loss", "agent", kind),
            ("shadow_loss", "shadow", SHADOW_OF[kind]),
        ):
            if col in rows and rows[col].notna().any():
                part = rows[["env", "variant", "run", "env_steps", col]].dropna()
                frames.append(part.rename(columns={col: "loss"}).assign(critic=label[k], role=role))
    cols = ["env", "variant", "run", "env_steps", "critic", "role", "loss"]
    return pd.concat(frames, ignore_index=True)[cols] if frames else pd.DataFrame(columns=cols)


def across_seeds(verdicts: pd.DataFrame, confidence: float = 0.95) -> pd.DataFrame:
    """The verdicts of :meth:`Results.verdicts` pooled over seeds.

    One row per env, agent, critics, measurement setting (:func:`setting_label`: measurements
    of other units, forms, Q estimators or oracle rollouts are never pooled) and training stage
    (checkpoint env steps over the run's budget, so runs of one budget line up): the number of
    seeds, their mean policy return, and for learned and for oracle critics the geometric mean
    over seeds of Var[SHPG]/Var[HOPG] with a t-interval on its log over seeds (the unit is the
    seed; each seed's bootstrap CI covers measurement noise only), and how many seeds' own CI
    favours SHPG, HOPG or neither. ``<which>_seeds`` counts the seeds with a ratio (a positive,
    finite one), which the interval is over. A seed whose checkpoint was measured more than once
    with one setting, with different results, is refused (ValueError naming the folders): which
    one to pool is the caller's choice.
    """
    keys = ["env", "agent", "training", "budget_steps", "critics", "setting", "stage"]
    cols = (
        keys
        + ["seeds", "checkpoint_steps", "policy_return"]
        + [
            f"{which}_{what}"
            for which in ("learned", "oracle")
            for what in (
                "ratio",
                "ratio_lo",
                "ratio_hi",
                "seeds",
                "shpg_lower",
                "hopg_lower",
                "tie",
            )
        ]
    )
    if verdicts.empty:
        return pd.DataFrame(columns=cols)
    for name, missing in (("setting", ""), ("training", ""), ("budget_steps", math.nan)):
        if name not in verdicts:
            verdicts = verdicts.assign(**{name: missing})
    ratios = ["learned_variance_ratio", "oracle_variance_ratio"]
    same = keys + ["seed", "checkpoint_steps"]
    for key, g in verdicts.groupby(same, sort=False, dropna=False):
        if len(g.drop_duplicates(ratios)) > 1:
            k = dict(zip(same, key))
            where = ", ".join(str(x) for x in g.get("measurement", pd.Series(["?"])).unique())
            raise ValueError(
                f"{k['env']} {k['agent']} seed {k['seed']}: checkpoint "
                f"{k['checkpoint_steps']:,} was measured more than once with one "
                f"setting ({k['setting']}) and the results differ: {where}; pool a "
                "folder that holds one of them"
            )
    # one row per seed and stage: a seed's last checkpoint there, should several round alike
    verdicts = verdicts.sort_values("checkpoint_steps", kind="stable").drop_duplicates(
        keys + ["seed"], keep="last"
    )
    rows = []
    for key, g in verdicts.groupby(keys, sort=True, dropna=False):
        steps = sorted(set(g["checkpoint_steps"]))
        row = dict(
            zip(keys, key),
            seeds=g["seed"].nunique(),
            checkpoint_steps=(
                f"{steps[0]:,}" if len(steps) == 1 else f"{steps[0]:,}-{steps[-1]:,}"
            ),
            policy_return=float(g["policy_return"].mean()),
        )
        for which in ("learned", "oracle"):
            ratios = g[f"{which}_variance_ratio"].to_numpy(dtype=float)
            ratios = ratios[np.isfinite(ratios) & (ratios > 0)]
            interval = log_t_interval(ratios, confidence)
            sides = g[f"{which}_lower_variance"]
            row.update(
                {
                    f"{which}_ratio": interval.estimate,
                    f"{which}_ratio_lo": interval.lo,
                    f"{which}_ratio_hi": interval.hi,
                    f"{which}_seeds": len(ratios),
                    f"{which}_shpg_lower": int((sides == "shpg").sum()),
                    f"{which}_hopg_lower": int((sides == "hopg").sum()),
                    f"{which}_tie": int((sides == "tie").sum()),
                }
            )
        rows.append(row)
    return pd.DataFrame(rows, columns=cols)


def across_seeds_table(pooled: pd.DataFrame) -> pd.DataFrame:
    """:func:`across_seeds` as a readable table (ratios with their intervals over seeds)."""
    out = pd.DataFrame(
        {
            "env": pooled["env"],
            "agent": pooled["agent"],
            "training": [t or "–" for t in pooled["training"]],
            "critics": pooled["critics"],
            "measurement": pooled["setting"],
            "stage (of budget)": [f"{s:.0%}" if math.isfinite(s) else "–" for s in pooled["stage"]],
            "checkpoint (env steps)": pooled["checkpoint_steps"],
            "seeds": pooled["seeds"],
            "policy return": pooled["policy_return"].round(3),
        }
    )
    for which in ("learned", "oracle"):
        out[f"{which}: Var[SHPG]/Var[HOPG] over seeds"] = [
            _ratio_text(v, lo, hi) + (f" ({used} of {n} seeds)" if used < n else "")
            for v, lo, hi, used, n in zip(
                pooled[f"{which}_ratio"],
                pooled[f"{which}_ratio_lo"],
                pooled[f"{which}_ratio_hi"],
                pooled[f"{which}_seeds"],
                pooled["seeds"],
            )
        ]
        counts = zip(
            pooled[f"{which}_shpg_lower"], pooled[f"{which}_hopg_lower"], pooled[f"{which}_tie"]
        )
        out[f"{which}: seeds SHPG / HOPG / tie"] = [f"{a} / {b} / {c}" for a, b, c in counts]
    return out


def _ratio_text(value: float, lo: float, hi: float) -> str:
    """A ratio with its interval: "–" for no point estimate (a side estimated <= 0), no
    interval where a bound is NaN (one seed: none over seeds); a bound may be inf (a side
    that cannot be told from 0), and is shown, not dropped."""

    def missing(x: float | None) -> bool:
        return x is None or math.isnan(x)

    point = "–" if missing(value) else f"{value:.3g}"
    if missing(lo) or missing(hi):
        return point
    return f"{point} [{lo:.3g}, {hi:.3g}]"


def verdict_table(verdicts: pd.DataFrame) -> pd.DataFrame:
    """The verdicts of :meth:`Results.verdicts` as a readable table: one row per measured
    checkpoint, unit (minibatches of episodes or of transitions) and weight form, the variance
    ratio Var[SHPG] / Var[HOPG] with its 95% CI and the lower-variance side, with learned and
    with oracle critics, the learned critics' MSE ratio, and whether Sec. 3.3's claim and its
    explanation hold (:func:`gradvar.measure.verdict.sec33`; "–": open)."""
    cols = [
        "env",
        "agent",
        "seed",
        "checkpoint (env steps)",
        "critics",
        "unit",
        "form",
        "learned: Var[SHPG]/Var[HOPG]",
        "learned: lower variance",
        "learned: MSE[SHPG]/MSE[HOPG]",
        "oracle: Var[SHPG]/Var[HOPG]",
        "oracle: lower variance",
        "Sec. 3.3 claim holds",
        "Sec. 3.3 explanation holds",
    ]
    if verdicts.empty:
        return pd.DataFrame(columns=cols)
    out = pd.DataFrame(
        {
            "env": verdicts["env"],
            "agent": verdicts["agent"],
            "seed": verdicts["seed"],
            "checkpoint (env steps)": verdicts["checkpoint_steps"],
            "critics": verdicts["critics"],
            "unit": verdicts["unit"] if "unit" in verdicts else "episodes",
            "form": verdicts["form"] if "form" in verdicts else "q",
        }
    )
    mse = [
        verdicts.get(f"learned_mse_ratio{x}", pd.Series(math.nan, verdicts.index))
        for x in ("", "_lo", "_hi")
    ]
    out["learned: MSE[SHPG]/MSE[HOPG]"] = [_ratio_text(v, lo, hi) for v, lo, hi in zip(*mse)]
    for which in ("learned", "oracle"):
        out[f"{which}: Var[SHPG]/Var[HOPG]"] = [
            _ratio_text(v, lo, hi)
            for v, lo, hi in zip(
                verdicts[f"{which}_variance_ratio"],
                verdicts[f"{which}_variance_ratio_lo"],
                verdicts[f"{which}_variance_ratio_hi"],
            )
        ]
        out[f"{which}: lower variance"] = verdicts[f"{which}_lower_variance"].fillna("–")
    for what in ("claim", "explanation"):
        out[f"Sec. 3.3 {what} holds"] = (
            verdicts[f"sec33_{what}_holds"].map({True: "yes", False: "no"}).fillna("–")
        )
    return out[cols]
