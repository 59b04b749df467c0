"""From results to figures: results discovery and tables (:mod:`gradvar.report.results`), plots
(:mod:`gradvar.report.plots`), the papermill studies runner (:mod:`gradvar.report.studies`) and
the self-contained HTML report (:mod:`gradvar.report.html`)."""

from gradvar.report.html import ReportError, build_report

__all__ = ["ReportError", "build_report"]
