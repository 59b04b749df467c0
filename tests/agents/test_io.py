"""The provenance line of benchmark results."""

from __future__ import annotations

import sys

import pandas as pd

from agents.io import machine, package_version, source_commit, write_benchmark_csv


def test_a_benchmark_csv_names_its_provenance_and_reads_back(tmp_path, monkeypatch):
    monkeypatch.setattr(sys, "argv", ["bench.py", "--k", "4,8", "--out", "a b.csv"])
    frame = pd.DataFrame({"env": ["cleaner", "heavenhell-3"], "rate": [1234.5678, 0.5]})
    path = tmp_path / "out" / "rows.csv"
    header = write_benchmark_csv(path, frame, "benchmarks/bench.py")
    text = path.read_text()
    assert text.startswith(header) and header.count("\n") == 1
    assert header.startswith(f"# gradvar {package_version()} at {source_commit()}, {machine()}, ")
    # the command as it can be pasted back into a shell
    assert header.rstrip().endswith("UTC, python benchmarks/bench.py --k 4,8 --out 'a b.csv'")
    back = pd.read_csv(path, comment="#")
    assert list(back.env) == ["cleaner", "heavenhell-3"]
    assert back.rate.tolist() == [1235.0, 0.5]  # four significant digits
    assert not list(path.parent.glob(".*.tmp"))
