"""The study notebooks of `gradvar study` and `gradvar report`.

Each ``*.ipynb`` here is a papermill notebook: a parameters cell, then it reads a results folder,
plots and tabulates. They are edited here and ship with the package as package data, so an
installed wheel runs them as a source checkout does (:mod:`gradvar.report.studies` finds them
through :func:`importlib.resources.files`).
"""
