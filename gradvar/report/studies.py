"""The study notebooks in ``studies/``: listing them, checking their inputs, running them.

A study is a papermill notebook (a cell tagged ``parameters``, kernel ``python3``) that reads what
`gradvar train`, `gradvar measure` or a sweep wrote and draws it; it never recomputes results.
``results_dir`` and ``output_dir`` are set by :func:`run_study`; every other parameter can be
given with ``-p NAME VALUE``. The notebooks live in the source tree (``studies/`` next to the
``gradvar`` package), so `gradvar study` needs the project installed in place (``pip install
-e .``), as the README does.
"""

from __future__ import annotations

import ast
import html
import json
import shutil
import tempfile
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any

import pandas as pd

from agents.io import atomic_write_text
from envs.errors import GradvarError
from gradvar.report import results as gr

#: The notebooks, shipped as package data of the ``studies`` package.
STUDIES_DIR = Path(str(resources.files("studies")))
KERNEL = "python3"
#: Parameters :func:`run_study` sets itself.
RESERVED = ("results_dir", "output_dir")
#: Parameters whose values are checked against a fixed set, in any study that has them.
CHOICES = {"source": tuple(gr.CURVE_SOURCES), "band": gr.BANDS}
#: Where an executed study goes by default, inside the results folder.
OUTPUT_SUBDIR = gr.STUDIES_SUBDIR


class StudyError(ValueError, GradvarError):
    """A study request that cannot be carried out (unknown study or parameter, failed run)."""


@dataclass(frozen=True)
class Parameter:
    """One notebook parameter: its default value, type name and help text."""

    name: str
    default: Any
    type_name: str
    help: str


@dataclass(frozen=True)
class Study:
    """One notebook of ``studies/``."""

    name: str
    path: Path
    title: str
    parameters: dict[str, Parameter]

    @property
    def user_parameters(self) -> dict[str, Parameter]:
        """The parameters a user may set (all but :data:`RESERVED`)."""
        return {k: p for k, p in self.parameters.items() if k not in RESERVED}


def _title(path: Path) -> str:
    nb = json.loads(path.read_text())
    for cell in nb.get("cells", []):
        if cell.get("cell_type") == "markdown":
            first = "".join(cell.get("source", "")).strip().splitlines()
            if first:
                return first[0].lstrip("# ").strip()
    return path.stem


def _load(path: Path) -> Study:
    import papermill as pm

    params = {}
    for name, info in pm.inspect_notebook(str(path)).items():
        try:
            default = ast.literal_eval(info["default"])
        except (ValueError, SyntaxError):
            default = info["default"]
        params[name] = Parameter(name, default, type(default).__name__, info.get("help", ""))
    return Study(path.stem, path, _title(path), params)


def list_studies() -> list[Study]:
    """Every study notebook, sorted by name."""
    if not STUDIES_DIR.is_dir():
        raise StudyError(
            f"no study notebooks at {STUDIES_DIR}: the installed package lacks "
            "its studies (reinstall gradvar)"
        )
    rank = {name: i for i, name in enumerate(_NEEDS)}  # the order of _NEEDS
    paths = sorted(STUDIES_DIR.glob("*.ipynb"), key=lambda p: (rank.get(p.stem, len(rank)), p.stem))
    return [_load(p) for p in paths]


def get_study(name: str) -> Study:
    """The study called ``name``; an unknown name raises :class:`StudyError` listing the valid."""
    found = {s.name: s for s in list_studies()}
    if name not in found:
        raise StudyError(f"unknown study {name!r}; valid: {', '.join(found)}")
    return found[name]


def _coerce(study: Study, param: Parameter, text: str) -> Any:
    kind = type(param.default)
    try:
        if kind is bool:
            low = text.strip().lower()
            if low not in ("true", "false", "1", "0", "yes", "no"):
                raise ValueError(text)
            value: Any = low in ("true", "1", "yes")
        elif kind in (int, float):
            value = kind(text)
        else:
            value = text
    except ValueError:
        wants = {"bool": "true or false", "int": "an integer", "float": "a number"}
        raise StudyError(
            f"parameter {param.name} of study {study.name} takes "
            f"{wants.get(param.type_name, param.type_name)}, got {text!r}"
        ) from None
    return value


def check_parameters(study: Study, params: dict[str, Any]) -> dict[str, Any]:
    """``params`` checked against the study: names, types (strings are converted) and choices."""
    valid = study.user_parameters
    out = {}
    for name, value in params.items():
        if name in RESERVED:
            raise StudyError(
                f"{name} is set by `gradvar study run` itself (use --results / --out), not with -p"
            )
        if name not in valid:
            raise StudyError(
                f"study {study.name} has no parameter {name!r}; valid: {', '.join(valid)}"
            )
        if isinstance(value, str) and not isinstance(valid[name].default, str):
            value = _coerce(study, valid[name], value)
        if name in CHOICES and value not in CHOICES[name]:
            raise StudyError(
                f"parameter {name} of study {study.name} must be one of "
                f"{', '.join(CHOICES[name])}, got {value!r}"
            )
        out[name] = value
    return out


# --- what each study needs ------------------------------------------------------------------------


def _need_runs(found: gr.Results) -> None:
    if not found.runs:
        raise gr.ResultsError(
            f"no training runs (`gradvar train` dirs: config.json + "
            f"metrics.parquet) under {found.root}; it holds {found.describe()}"
        )


def _need_solves(found: gr.Results) -> None:
    if found.solves().empty:
        raise gr.ResultsError(
            f"no solve figures under {found.root}: it needs training runs of envs with a known "
            f"optimum (config.json + metrics.parquet) or a sweep export's solves.csv; it holds "
            f"{found.describe()}"
        )


def _need_measurements_or_gradients(found: gr.Results) -> None:
    if not found.measurements and not found.logs_gradients():
        raise gr.ResultsError(
            f"no gradient results under {found.root}: it needs `gradvar measure` outputs "
            f"(verdict.json + summary.parquet) or runs trained with --log-gradients "
            f"(gradients.parquet); it holds {found.describe()}"
        )


def _need_critic_errors(found: gr.Results) -> None:
    if gr.critic_errors(found.decomposition()).empty:
        raise gr.ResultsError(
            f"no critic errors under {found.root}: it needs `gradvar measure` outputs with the "
            f"oracle estimators (decomposition.parquet rows critic_value_mse_h/_hs); it holds "
            f"{found.describe()}"
        )


#: Each study's check of its inputs, in the order studies are listed and reported: returns
#: first, then their gradients, then the critics behind them.
_NEEDS: dict[str, Callable[[gr.Results], None]] = {
    "learning_curves": _need_runs,
    "agent_comparison": _need_solves,
    "gradient_variance": _need_measurements_or_gradients,
    "critic_learning": _need_critic_errors,
}


def open_study(
    name: str,
    results_dir: str | Path,
    envs: str | Iterable[str] = "",
    agents: str | Iterable[str] = "",
    **params: Any,
) -> gr.Results:
    """The results a study reads, filtered to ``envs`` and ``agents`` ("": all).

    Raises :class:`gradvar.report.results.ResultsError` with a message naming what the folder holds
    when it has nothing for this study (or, for gradient_variance, lacks the ``checkpoints`` or
    ``estimators`` asked for): the CLI calls it before starting papermill, and each notebook
    calls it in its first cell. ``params`` are the study's other parameters; only those that
    select results are checked here.
    """
    if not str(results_dir):
        raise gr.ResultsError(
            "results_dir is not set: pass --results DIR (or -p results_dir DIR to papermill)"
        )
    found = gr.discover(results_dir)
    if not found.runs and not found.measurements:
        raise gr.ResultsError(
            f"no results under {found.root}: no `gradvar train` runs "
            "(config.json + metrics.parquet) and no `gradvar measure` outputs "
            "(verdict.json + summary.parquet)"
        )
    found = found.select(envs, agents)
    if name not in _NEEDS:
        raise StudyError(f"unknown study {name!r}; valid: {', '.join(_NEEDS)}")
    _NEEDS[name](found)
    if name == "gradient_variance":
        found.measured(params.get("checkpoints", ""), params.get("estimators", ""))
    return found


def applicable(name: str, results_dir: str | Path, params: dict[str, Any]) -> str | None:
    """None if ``name`` can run on ``results_dir`` with ``params``, else why not."""
    try:
        open_study(name, results_dir, **params)
    except gr.ResultsError as err:
        return str(err)
    return None


# --- running --------------------------------------------------------------------------------------


def default_output(results_dir: str | Path, name: str) -> Path:
    """``<results_dir>/studies/<name>``: where `gradvar study run` writes by default."""
    return Path(results_dir).expanduser().resolve() / OUTPUT_SUBDIR / name


def executed_notebook(out: Path, name: str) -> Path:
    return Path(out) / f"{name}.ipynb"


def executed_parameters(path: Path) -> dict[str, Any]:
    """The parameters an executed study ran with (papermill's record in its metadata)."""
    nb = json.loads(Path(path).read_text())
    return dict(nb.get("metadata", {}).get("papermill", {}).get("parameters", {}))


def _check_kernel() -> None:
    from jupyter_client.kernelspec import KernelSpecManager, NoSuchKernel

    try:
        KernelSpecManager().get_kernel_spec(KERNEL)
    except NoSuchKernel:
        raise StudyError(
            f"no Jupyter kernel {KERNEL!r}: install ipykernel into this environment "
            "(`python -m ipykernel install --sys-prefix`)"
        ) from None


def run_study(
    name: str,
    results_dir: str | Path,
    params: dict[str, Any] | None = None,
    out: str | Path | None = None,
    force: bool = False,
    timeout: int = 600,
) -> Path:
    """Execute study ``name`` on ``results_dir`` through papermill; returns the executed notebook.

    The output folder (default :func:`default_output`) gets ``<name>.ipynb`` and the study's
    tables as CSV files. It is written into a temporary folder beside it and renamed into place
    only when every cell ran, so a finished study is never half-overwritten; an existing one is
    replaced only with ``force``. ``timeout`` limits each cell (seconds). A failing cell raises
    :class:`StudyError` naming it, with the partly executed notebook left in ``<out>.failed``.
    """
    import papermill as pm
    from papermill.exceptions import PapermillExecutionError

    study = get_study(name)
    values = check_parameters(study, dict(params or {}))
    results_dir = Path(results_dir).expanduser().resolve()
    out = Path(out).expanduser().resolve() if out is not None else default_output(results_dir, name)
    target = executed_notebook(out, name)
    open_study(name, results_dir, **values)
    if target.exists() and not force:
        raise StudyError(
            f"{out} already holds an executed {name} study; choose another --out or pass --force"
        )
    _check_kernel()
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(dir=out.parent, prefix=f".{out.name}.", suffix=".tmp"))
    try:
        pm.execute_notebook(
            str(study.path),
            str(executed_notebook(tmp, name)),
            parameters={**values, "results_dir": str(results_dir), "output_dir": "."},
            kernel_name=KERNEL,
            cwd=str(tmp),
            progress_bar=False,
            log_output=False,
            start_timeout=120,
            execution_timeout=timeout,
        )
    except PapermillExecutionError as err:
        failed = out.with_name(out.name + ".failed")
        shutil.rmtree(failed, ignore_errors=True)
        tmp.rename(failed)
        raise StudyError(
            f"study {name} failed in cell {err.exec_count}: {err.ename}: "
            f"{err.evalue} (the notebook as far as it ran: "
            f"{executed_notebook(failed, name)})"
        ) from None
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    _replace_dir(tmp, out)
    shutil.rmtree(out.with_name(out.name + ".failed"), ignore_errors=True)
    return target


def _replace_dir(new: Path, out: Path) -> None:
    """Move ``new`` to ``out``, replacing an old ``out`` (renames only: never half-written)."""
    if out.exists():
        old = Path(tempfile.mkdtemp(dir=out.parent, prefix=f".{out.name}.", suffix=".old"))
        out.rename(old / out.name)
        new.rename(out)
        shutil.rmtree(old, ignore_errors=True)
    else:
        new.rename(out)


# --- helpers the notebooks call -------------------------------------------------------------------


def table(frame: pd.DataFrame, output_dir: str, name: str, shown: pd.DataFrame | None = None):
    """Write ``frame`` as ``<output_dir>/tables/<name>.csv`` (not when output_dir is "") and
    return what to display: ``shown`` (default ``frame``) with 4 decimals."""
    if output_dir:
        atomic_write_text(Path(output_dir) / "tables" / f"{name}.csv", frame.to_csv(index=False))
    shown = frame if shown is None else shown
    return shown.style.format(precision=4, thousands=",", na_rep="–").hide(axis="index")


def short_tracebacks(on: bool) -> None:
    """In a notebook, show errors as one line ``ResultsError: ...`` (on) or in full (off).

    The first cell of each study turns it on around :func:`open_study` so a folder without the
    study's inputs reads as one clear message in papermill's error, then turns it off again.
    """
    from IPython import get_ipython

    shell = get_ipython()
    if shell is not None:
        shell.InteractiveTB.set_mode(mode="Minimal" if on else "Context")


def statements(verdicts: pd.DataFrame, fold: bool = False):
    """The verdicts' plain-language statements as a list, one per measured checkpoint and
    form; ``fold``: inside a closed ``<details>`` element (many measurements)."""
    from IPython.display import HTML, Markdown

    if verdicts.empty:
        return Markdown("No measurements (`gradvar measure`) among these results: no verdict.")
    items = "".join(
        f"<li><b>{html.escape(f'{r.env} {r.agent} seed {r.seed} @ {r.checkpoint_steps:,} steps')}"
        f"{html.escape(', form ' + str(r.form)) if 'form' in verdicts else ''}</b> "
        f"({html.escape(str(r.measurement))}): {html.escape(str(r.statement))}</li>"
        for r in verdicts.itertuples()
    )
    listed = f"<ul>{items}</ul>"
    if fold:
        listed = _details(listed, f"the verdict of each of {len(verdicts)} measured checkpoint(s)")
    return HTML(listed)


def folded(content: Any, summary: str):
    """``content`` (HTML text, or anything with ``to_html``, as a pandas Styler) inside a closed
    ``<details>`` element headed ``summary``, as IPython HTML: long per-measurement output that
    a reader opens on demand."""
    from IPython.display import HTML

    return HTML(_details(content if isinstance(content, str) else content.to_html(), summary))


def _details(text: str, summary: str) -> str:
    return f"<details><summary>{html.escape(summary)}</summary>{text}</details>"


def each_measurement(n: int, limit: int) -> bool:
    """Whether a study draws each of ``n`` measurements' own figures and tables: ``limit`` is
    the study parameter ``figures_per_measurement`` (-1: always, 0: never)."""
    return limit < 0 or n <= limit
