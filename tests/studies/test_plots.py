"""The cosine panel of the minibatch-scaling figure: the noise-corrected cosine where it was
measured, and an unresolved reference said so in the figure itself."""

import math

import matplotlib

matplotlib.use("Agg")

import pandas as pd  # noqa: E402

from gradvar.report.plots import minibatch_scaling  # noqa: E402


def summary(cos_true: float, split: float) -> pd.DataFrame:
    rows = []
    for est in ("hopg", "shpg"):
        for m in (1, 2):
            rows.append(
                {
                    "checkpoint_steps": 100,
                    "estimator": est,
                    "batch_size": m,
                    "unit": "episodes",
                    "form": "q",
                    "per_episode_variance": 1.0,
                    "per_episode_variance_lo": 0.9,
                    "per_episode_variance_hi": 1.1,
                    "trace_cov": 1.0 / m,
                    "trace_cov_lo": 0.9 / m,
                    "trace_cov_hi": 1.1 / m,
                    "cos_ref_mean": 0.1,
                    "cos_ref_lo": 0.05,
                    "cos_ref_hi": 0.15,
                    "cos_true_mean": cos_true,
                    "cos_true_lo": cos_true - 0.1,
                    "cos_true_hi": cos_true + 0.1,
                    "ref_split_half_cos": split,
                }
            )
    return pd.DataFrame(rows)


def test_the_cosine_panel_draws_the_corrected_cosine_and_says_when_g_is_unresolved():
    fig = minibatch_scaling(summary(0.6, 0.4), "t")
    panel = fig.axes[2]
    assert "noise-corrected" in panel.get_ylabel()
    drawn = [y for line in panel.get_lines() for y in line.get_ydata()]
    assert any(math.isclose(y, 0.6) for y in drawn) and not any(math.isclose(y, 0.1) for y in drawn)
    assert any("not resolved" in t.get_text() for t in panel.texts)
    # without the corrected cosine: the raw one, labelled so; a resolved reference: no note
    raw = summary(math.nan, 0.995)
    fig = minibatch_scaling(raw, "t")
    panel = fig.axes[2]
    assert "raw" in panel.get_ylabel() and not panel.texts
