"""`gradvar report`: executed studies turned into one self-contained HTML file.

The report is one page: a header (results folder, date, package version, the parameters and
execution time of each study, the verdict table, a table of contents and, collapsed, the config
of every run and measurement used), then each study's text, tables and figures with the code
hidden. Figures are inline PNG, styles inline, and no script is loaded, so it opens from disk
with no server and no network. Studies not yet executed (or executed with other parameters,
with ``force``) are run first through :func:`gradvar.report.studies.run_study`.
"""

from __future__ import annotations

import base64
import datetime as dt
import html
import io
import json
import re
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import nbformat
import pandas as pd

from agents.io import atomic_write_text, package_version, source_commit
from envs.errors import GradvarError
from gradvar.report import results as gr
from gradvar.report import studies as st

TEMPLATES = Path(__file__).resolve().parent / "templates"
TEMPLATE = "gradvar_report"
#: A tag or CSS rule that would make the browser fetch something: never in a report.
_FETCH = re.compile(
    r"<(?:script|link|img|iframe|source|video|audio|embed)\b[^>]*\b(?:src|href)"
    r"\s*=\s*[\"']?(?:https?:)?//|url\(\s*[\"']?(?:https?:)?//",
    re.I,
)

CSS = """
.gv-header { max-width: 1200px; margin: 0 auto 1.5em auto; font-size: 14px; }
.gv-header h1 { font-size: 1.8em; margin: 0.4em 0; }
.gv-header h2 { font-size: 1.35em; margin: 1em 0 0.4em 0; border-bottom: 1px solid #ccc; }
table.gv-table { border-collapse: collapse; margin: 0.5em 0; font-size: 13px;
  display: block; max-width: 100%; overflow-x: auto; }
table.gv-table th, table.gv-table td { border: 1px solid #bbb !important; padding: 3px 8px;
  text-align: left !important; vertical-align: top; }
table.gv-verdict td { white-space: nowrap !important; }
table.gv-table th { background: #eef2f6; }
table.gv-verdict td.shpg { background: #fdebd0; }
table.gv-verdict td.hopg { background: #d6eaf8; }
.gv-statements li { margin: 0.3em 0; }
.gv-toc ul { margin: 0.2em 0; }
.gv-warning { color: #a04000; font-weight: bold; }
details { margin: 0.3em 0; }
details > summary { cursor: pointer; }
.jp-OutputArea-output img { max-width: 100%; height: auto; }
.jp-OutputArea-output td { white-space: nowrap !important; }
@media print { details { display: block; } .gv-header { max-width: none; } }
"""


class ReportError(ValueError, GradvarError):
    """A report request that cannot be carried out as asked (existing output, stale study)."""


def _slug(text: str) -> str:
    return re.sub(r"[^a-z0-9]+", "-", text.lower()).strip("-") or "section"


def _effective(study: st.Study, params: dict[str, Any]) -> dict[str, Any]:
    """Every parameter of ``study`` as it runs with ``params`` (defaults filled in)."""
    return {**{k: p.default for k, p in study.parameters.items()}, **params}


def _study_params(chosen: list[st.Study], params: dict[str, Any]) -> dict[str, dict[str, Any]]:
    """Each study's share of ``params`` (checked); a name no chosen study has is an error."""
    known = {k for s in chosen for k in s.user_parameters}
    unknown = sorted(set(params) - known)
    if unknown:
        raise st.StudyError(
            f"no chosen study has parameter(s) {', '.join(unknown)}; valid: "
            f"{', '.join(sorted(known))}"
        )
    return {
        s.name: st.check_parameters(s, {k: v for k, v in params.items() if k in s.user_parameters})
        for s in chosen
    }


def _executed(
    study: st.Study,
    results_dir: Path,
    params: dict[str, Any],
    force: bool,
    rerun: bool,
    timeout: int,
) -> Path:
    """The executed notebook of ``study`` for ``params``, running it when needed."""
    out = st.default_output(results_dir, study.name)
    path = st.executed_notebook(out, study.name)
    wanted = {**params, "results_dir": str(results_dir), "output_dir": "."}
    if path.exists() and not rerun:
        stored = st.executed_parameters(path)
        if _effective(study, stored) == _effective(study, wanted):
            return path
        if not force:
            changed = {
                k: (stored.get(k), v)
                for k, v in _effective(study, wanted).items()
                if _effective(study, stored).get(k) != v
            }
            raise ReportError(
                f"{path} was executed with other parameters (stored, asked): "
                f"{changed}; pass --force to rerun it, or --rerun"
            )
    return st.run_study(study.name, results_dir, params, out=out, force=True, timeout=timeout)


def _table(
    frame: pd.DataFrame, cls: str = "", table_id: str = "", cell_class: dict[str, Any] | None = None
) -> str:
    """A plain HTML table (escaped) with optional per-column cell classes."""
    head = "".join(f"<th>{html.escape(str(c))}</th>" for c in frame.columns)
    rows = []
    for _, r in frame.iterrows():
        cells = []
        for c in frame.columns:
            css = (cell_class or {}).get(c)
            klass = f' class="{html.escape(str(css(r[c])))}"' if css else ""
            cells.append(f"<td{klass}>{html.escape(_fmt(r[c]))}</td>")
        rows.append("<tr>" + "".join(cells) + "</tr>")
    attrs = (f' id="{table_id}"' if table_id else "") + f' class="gv-table {cls}"'
    return f"<table{attrs}><thead><tr>{head}</tr></thead><tbody>{''.join(rows)}</tbody></table>"


def _fmt(value: Any) -> str:
    if isinstance(value, float):
        return f"{value:.4g}"
    if isinstance(value, (list, tuple, dict)):
        return json.dumps(value)
    return str(value)


def _config_table(config: dict[str, Any]) -> str:
    frame = pd.DataFrame({"field": list(config), "value": [_fmt(v) for v in config.values()]})
    return _table(frame)


def _winner(side: Any) -> str:
    """The CSS class that colours a lower-variance cell by its winner."""
    return side if side in ("shpg", "hopg") else ""


def _verdict_html(found: gr.Results) -> str:
    verdicts = found.verdicts()
    if verdicts.empty:
        note = (
            "<p>No <code>gradvar measure</code> results among these results: there is no "
            "verdict on Sec. 3.3 to show.</p>"
        )
        empty = pd.DataFrame({"verdict": ["no measurements"]})
        return note + _table(empty, "gv-verdict", "verdict-table")
    per_seed = _table(
        gr.verdict_table(verdicts),
        "gv-verdict",
        "verdict-table",
        {"learned: lower variance": _winner, "oracle: lower variance": _winner},
    )
    items = "".join(
        f"<li><b>{html.escape(f'{r.env} {r.agent} seed {r.seed} @ {r.checkpoint_steps:,}')}"
        f"</b>: {html.escape(r.statement)}</li>"
        for r in verdicts.itertuples()
    )
    per_seed += (
        "<p>Var[SHPG]/Var[HOPG] per unit with its 95% paired-bootstrap CI; below 1 "
        "favours SHPG.</p><ul class='gv-statements'>" + items + "</ul>"
    )
    pooled = gr.across_seeds(verdicts)
    if not (pooled["seeds"] > 1).any():
        return per_seed
    # with several seeds the pooled table is the answer (the seed is the unit) and comes
    # first; the per-seed rows, one per measured checkpoint, unit and form, fold away
    return (
        "<h3 id='across-seeds'>Across seeds</h3>"
        + _table(gr.across_seeds_table(pooled), "gv-verdict", "across-seeds-table")
        + "<p>Per training stage (checkpoint over the run's budget): the geometric mean "
        "over seeds with a 95% t-interval over seeds, and how many seeds' own CI "
        "favours each side.</p>"
        + f"<details><summary>Per seed: {len(verdicts)} measured checkpoint(s) and "
        "form(s)</summary>" + per_seed + "</details>"
    )


def _header(
    found: gr.Results,
    used: list[tuple[st.Study, Path]],
    skipped: dict[str, str],
    toc: list[tuple[int, str, str]],
) -> str:
    now = dt.datetime.now(dt.timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
    meta = pd.DataFrame(
        {
            "": ["results folder", "generated", "gradvar version", "source commit"],
            "value": [
                _shown_path(found.root),
                now,
                package_version(),
                source_commit() or "unknown",
            ],
        }
    )
    newest = max(
        [_mtime(r.path / "metrics.parquet") for r in found.runs]
        + [_mtime(m.path / "summary.parquet") for m in found.measurements],
        default=0.0,
    )
    rows = []
    for study, path in used:
        nb = json.loads(path.read_text())
        shown = {
            k: v
            for k, v in _effective(study, st.executed_parameters(path)).items()
            if k not in st.RESERVED
        }
        ended = nb.get("metadata", {}).get("papermill", {}).get("end_time") or ""
        if ended:  # papermill's ISO time, shown as the header's date is
            ended = dt.datetime.fromisoformat(ended).strftime("%Y-%m-%d %H:%M UTC")
        stale = " (results changed since)" if newest > path.stat().st_mtime else ""
        rows.append(
            {
                "study": study.name,
                "parameters": ", ".join(f"{k}={v!r}" for k, v in shown.items()),
                "executed": f"{ended}{stale}",
            }
        )
    parts = [
        "<div class='gv-header'>",
        f"<h1>gradvar report: {html.escape(found.root.name)}</h1>",
        _table(meta),
        "<h2 id='studies'>Studies</h2>",
        _table(pd.DataFrame(rows)),
    ]
    if any("results changed since" in r["executed"] for r in rows):
        parts.append(
            "<p class='gv-warning'>Some studies were executed before the newest results "
            "were written: rerun them with <code>gradvar report --rerun</code>.</p>"
        )
    for name, reason in skipped.items():
        parts.append(f"<p>Study <b>{html.escape(name)}</b> not included: {html.escape(reason)}</p>")
    parts += [
        "<h2 id='verdict'>Verdict</h2>",
        _verdict_html(found),
        "<h2 id='contents'>Contents</h2>",
        _toc(toc),
        "<h2 id='configs'>Configs</h2>",
        _configs(found),
        "</div>",
    ]
    return "\n".join(parts)


def _shown_path(path: Path) -> str:
    """``path`` relative to the working directory when inside it: a shared report should not
    show this machine's folders."""
    try:
        return str(path.relative_to(Path.cwd()))
    except ValueError:
        return str(path)


def _mtime(path: Path) -> float:
    return path.stat().st_mtime if path.exists() else 0.0


def _toc(entries: list[tuple[int, str, str]]) -> str:
    """Nested lists of (level, text, id)."""
    out, depth = ["<nav class='gv-toc'>"], 0
    for level, text, anchor in entries:
        while depth < level:
            out.append("<ul>")
            depth += 1
        while depth > level:
            out.append("</ul>")
            depth -= 1
        out.append(f"<li><a href='#{anchor}'>{html.escape(text)}</a></li>")
    out += ["</ul>"] * depth + ["</nav>"]
    return "".join(out)


def shared_fields(configs: list[dict[str, Any]]) -> tuple[dict[str, Any], list[dict[str, Any]]]:
    """(the fields every config has with one value, each config's other fields): a grid's
    runs of one env and agent share all but a few fields, so the report shows those once."""
    if not configs:
        return {}, []

    def same(key: str) -> bool:
        first = json.dumps(configs[0].get(key), sort_keys=True)
        return all(key in c and json.dumps(c[key], sort_keys=True) == first for c in configs)

    shared = {k: v for k, v in configs[0].items() if same(k)}
    return shared, [{k: v for k, v in c.items() if k not in shared} for c in configs]


def _config_group(title: str, items: list[tuple[str, dict[str, Any]]]) -> str:
    """One env and agent's configs, folded: the shared fields once, then each item's own."""
    shared, own = shared_fields([config for _, config in items])
    parts = [f"<details><summary>{html.escape(title)}</summary>"]
    if len(items) > 1 and shared:
        parts.append(f"<p>Shared by all {len(items)}:</p>{_config_table(shared)}")
    for (label, _), extra in zip(items, own if len(items) > 1 else [shared]):
        body = _config_table(extra) if extra else "<p>no other fields</p>"
        parts.append(f"<details><summary>{html.escape(label)}</summary>{body}</details>")
    return "".join(parts) + "</details>"


def _configs(found: gr.Results) -> str:
    """The config of every run and measurement used, folded per env and agent."""
    runs: dict[tuple[str, str], list[tuple[str, dict[str, Any]]]] = {}
    for r in found.runs:
        state = "finished" if r.finished else "unfinished"
        where = found.relative(r.path) if r.job_id is None else f"sweep dataset, job {r.job_id}"
        label = f"{r.env} {r.agent} seed {r.seed} — {where} ({state})"
        runs.setdefault((r.env, r.agent), []).append((label, r.config))
    measured: dict[tuple[str, str], list[tuple[str, dict[str, Any]]]] = {}
    for m in found.measurements:
        config = {
            **m.config.get("measure", {}),
            "checkpoints": m.config.get("checkpoints"),
            "package_version": m.config.get("package_version"),
        }
        label = f"{m.env} {m.agent} seed {m.seed} — {found.relative(m.path)}"
        measured.setdefault((m.env, m.agent), []).append((label, config))
    parts = [f"<details><summary>{len(found.runs)} run(s) used</summary>"]
    for (env, agent), items in runs.items():
        parts.append(_config_group(f"{env} {agent}: {len(items)} run(s)", items))
    parts.append("</details>")
    parts.append(f"<details><summary>{len(found.measurements)} measurement(s) used</summary>")
    for (env, agent), items in measured.items():
        parts.append(_config_group(f"{env} {agent}: {len(items)} measurement(s)", items))
    parts.append("</details>")
    return "".join(parts)


def _study_cells(
    study: st.Study, path: Path, toc: list[tuple[int, str, str]], taken: set[str]
) -> list[nbformat.NotebookNode]:
    """The executed study's cells for the report: headings one level down with stable ids
    (recorded in ``toc``), outputs without stderr (warnings), no parameter or empty cells."""
    nb = nbformat.read(path, as_version=4)
    cells = []
    section = study.title
    for cell in nb.cells:
        tags = set(cell.get("metadata", {}).get("tags", []))
        if cell.cell_type == "markdown":
            lines = []
            for line in cell.source.splitlines():
                m = re.match(r"^(#{1,5})\s+(.*)$", line)
                if m:
                    level, text = len(m.group(1)), m.group(2).strip()
                    anchor = base = f"{study.name}-{_slug(text)}"
                    k = 1
                    while anchor in taken:
                        k += 1
                        anchor = f"{base}-{k}"
                    taken.add(anchor)
                    toc.append((level, text, anchor))
                    section = text
                    lines += [f'<a id="{anchor}"></a>', "", "#" * (level + 1) + " " + text]
                else:
                    lines.append(line)
            cells.append(nbformat.v4.new_markdown_cell("\n".join(lines)))
        elif cell.cell_type == "code" and not tags & {"parameters", "injected-parameters"}:
            outputs = [
                o
                for o in cell.outputs
                if not (o.output_type == "stream" and o.get("name") == "stderr")
            ]
            for o in outputs:  # alt text for the figures: the section they illustrate
                if "image/png" in o.get("data", {}):
                    o.setdefault("metadata", {}).setdefault("image/png", {})["alt"] = (
                        f"figure: {section} ({study.title})"
                    )
            if outputs:
                new = nbformat.v4.new_code_cell("")
                new.outputs = outputs
                cells.append(new)
    return cells


def build_report(
    results_dir: str | Path,
    out: str | Path,
    names: Iterable[str] = (),
    params: dict[str, Any] | None = None,
    force: bool = False,
    rerun: bool = False,
    timeout: int = 600,
) -> Path:
    """Write the report of ``results_dir`` to ``out`` (module doc); returns ``out``.

    ``names``: the studies to include (default: every study the results can feed; the others
    are listed with the reason). ``params``: study parameters, each given to the studies that
    have it (``envs`` and ``agents`` also select the runs listed in the header). An existing
    ``out`` is replaced only with ``force``; ``rerun`` executes every study afresh.
    """
    results_dir = Path(results_dir).expanduser().resolve()
    out = Path(out).expanduser().resolve()
    if out.exists() and not force:
        raise ReportError(f"{out} already exists; choose another -o or pass --force")
    params = dict(params or {})
    requested = list(dict.fromkeys(names))
    chosen = [st.get_study(n) for n in requested] if requested else st.list_studies()
    per_study = _study_params(chosen, params)
    found = gr.discover(results_dir)
    if not found.runs and not found.measurements:
        raise gr.ResultsError(
            f"nothing to report under {found.root}: no `gradvar train` runs "
            "(config.json + metrics.parquet) and no `gradvar measure` outputs "
            "(verdict.json + summary.parquet)"
        )
    found = found.select(params.get("envs", ""), params.get("agents", ""))
    used, skipped = [], {}
    for study in chosen:
        reason = st.applicable(study.name, results_dir, per_study[study.name])
        if reason is not None:
            if requested:
                raise gr.ResultsError(f"study {study.name}: {reason}")
            skipped[study.name] = reason
            continue
        used.append(
            (study, _executed(study, results_dir, per_study[study.name], force, rerun, timeout))
        )
    if not used:
        raise gr.ResultsError(
            "no study can run on these results: "
            + "; ".join(f"{k}: {v}" for k, v in skipped.items())
        )

    toc: list[tuple[int, str, str]] = []
    taken: set[str] = set()
    body = [c for study, path in used for c in _study_cells(study, path, toc, taken)]
    header = nbformat.v4.new_code_cell("")
    header.outputs = [
        nbformat.v4.new_output(
            "display_data",
            data={"text/html": _header(found, used, skipped, [(1, "Verdict", "verdict")] + toc)},
        )
    ]
    book = nbformat.v4.new_notebook(cells=[header, *body])
    page = _export(book, f"gradvar report: {found.root.name}")
    atomic_write_text(out, page)
    out.chmod(0o644)  # a page to share: readable by all, like any file a browser saves
    return out


#: Figures wider than this are scaled down to it (the page is at most about 1200 px wide).
MAX_IMAGE_WIDTH = 900
_PNG = re.compile(r"data:image/png;base64,([A-Za-z0-9+/=]+)")
_STYLE = re.compile(r"<style[^>]*>(.*?)</style>", re.S)


def compact_png(data: bytes, max_width: int = MAX_IMAGE_WIDTH) -> bytes:
    """A PNG re-encoded with a 256-colour palette, scaled down to ``max_width`` if wider.

    Plots have few colours, so the palette keeps them sharp at about a third of the bytes;
    the original is returned where re-encoding would not make it smaller.
    """
    from PIL import Image

    image = Image.open(io.BytesIO(data)).convert("RGB")
    if image.width > max_width:
        image = image.resize(
            (max_width, round(image.height * max_width / image.width)), Image.Resampling.LANCZOS
        )
    out = io.BytesIO()
    image.quantize(colors=256, method=Image.Quantize.MEDIANCUT).save(out, "PNG", optimize=True)
    return out.getvalue() if out.tell() < len(data) else data


def compact_images(page: str) -> str:
    """``page`` with every inline PNG passed through :func:`compact_png`."""

    def shrink(match: re.Match) -> str:
        png = compact_png(base64.b64decode(match.group(1)))
        return "data:image/png;base64," + base64.b64encode(png).decode()

    return _PNG.sub(shrink, page)


def refresh_file(path: str | Path) -> Path:
    """Bring a report already written up to today's presentation, atomically and in place: its
    inline figures compacted (:func:`compact_images`) and its stylesheet replaced by
    :data:`CSS`. Its content (text, tables, numbers, figures' pixels up to the palette) stays."""
    path = Path(path)
    page = path.read_text()
    styles = [m for m in _STYLE.finditer(page) if ".gv-header" in m.group(1)]
    if len(styles) != 1:
        raise ReportError(f"{path} is not a gradvar report (no single gradvar stylesheet)")
    start, end = styles[0].span(1)
    page = page[:start] + "\n" + CSS + page[end:]
    atomic_write_text(path, compact_images(page))
    path.chmod(0o644)
    return path


def _export(book: nbformat.NotebookNode, title: str) -> str:
    from nbconvert import HTMLExporter

    exporter = HTMLExporter(
        template_name=TEMPLATE,
        extra_template_basedirs=[str(TEMPLATES)],
        exclude_input=True,
        exclude_input_prompt=True,
        exclude_output_prompt=True,
    )
    page, _ = exporter.from_notebook_node(
        book, resources={"gradvar_css": CSS, "metadata": {"name": title}}
    )
    found = _FETCH.search(page)
    if found:  # the template must not let anything through that a browser would fetch
        raise RuntimeError(f"the report would fetch {found.group(0)!r}: fix the template")
    return compact_images(page)
