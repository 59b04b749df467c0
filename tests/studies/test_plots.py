"""The cosine panel of the minibatch-scaling figure: the noise-corrected cosine where it was
measured, and an unresolved reference said so in the figure itself."""

import math

import matplotlib

matplotlib.use("Agg")

import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402
import pytest  # noqa: E402
from matplotlib.collections import PathCollection as Scatter  # noqa: E402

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


# --- the pooled figures: what they draw is the pooled numbers ------------------------------------


def verdicts_two_seeds() -> pd.DataFrame:
    """Two seeds at two stages, one setting: learned ratios 0.5 and 2 at 10% (geometric mean
    1), 0.25 and 0.25 at 100%; oracle ratios 1."""
    rows = []
    for seed, (early, final) in enumerate(((0.5, 0.25), (2.0, 0.25))):
        for stage, ratio in ((0.1, early), (1.0, final)):
            rows.append(
                {
                    "env": "e",
                    "agent": "asym-ac",
                    "seed": seed,
                    "measurement": f"m{seed}-{stage}",
                    "critics": "fitted",
                    "unit": "episodes",
                    "form": "q",
                    "setting": "episodes, form q",
                    "training": "",
                    "checkpoint_steps": int(stage * 1000),
                    "budget_steps": 1000,
                    "stage": stage,
                    "policy_return": 0.0,
                    "learned_variance_ratio": ratio,
                    "learned_lower_variance": "tie",
                    "oracle_variance_ratio": 1.0,
                    "oracle_lower_variance": "tie",
                }
            )
    return pd.DataFrame(rows)


def test_pooled_variance_ratios_draw_the_geometric_mean_over_seeds_and_each_seed():
    from gradvar.report import results as gr
    from gradvar.report.plots import variance_ratios_pooled

    verdicts = verdicts_two_seeds()
    fig = variance_ratios_pooled(verdicts, gr.across_seeds(verdicts))
    ax = fig.axes[0]
    lines = {c.get_label(): c.lines[0] for c in ax.containers}  # errorbar: the data line
    learned = next(v for k, v in lines.items() if k.startswith("learned"))
    oracle = next(v for k, v in lines.items() if k.startswith("oracle"))
    assert list(learned.get_xdata()) == [0.1, 1.0]
    assert list(learned.get_ydata()) == pytest.approx([1.0, 0.25])  # sqrt(0.5 * 2) = 1
    assert list(oracle.get_ydata()) == pytest.approx([1.0, 1.0])
    # each seed's own ratio is a point: 2 seeds x 2 stages for each of the two lines
    points = np.concatenate([c.get_offsets() for c in ax.collections if isinstance(c, Scatter)])
    assert sorted(np.round(points[:, 1], 6)) == sorted([0.5, 2.0, 0.25, 0.25] + [1.0] * 4)
    assert ax.get_yscale() == "log"


def staged_verdicts(checkpoints: dict[str, list[tuple[int, float]]]) -> pd.DataFrame:
    """Verdict rows giving each measurement's checkpoints their stages."""
    return pd.DataFrame(
        [
            {
                "measurement": m,
                "checkpoint_steps": c,
                "stage": stage,
                "training": "",
                "budget_steps": 1000,
            }
            for m, stages in checkpoints.items()
            for c, stage in stages
        ]
    )


def measured_summary() -> pd.DataFrame:
    rows = []
    for seed, (bias_sq, mse) in enumerate(((1.0, 4.0), (3.0, 4.0), (40.0, 4.0))):
        for est in ("hopg", "shpg", "mc"):
            for m in (1, 2):  # only M = 1 is drawn
                rows.append(
                    {
                        "env": "e",
                        "agent": "asym-ac",
                        "seed": seed,
                        "measurement": f"m{seed}",
                        "checkpoint_steps": 500,
                        "critics": "fitted",
                        "unit": "episodes",
                        "form": "q",
                        "estimator": est,
                        "batch_size": m,
                        "bias_sq": (bias_sq if m == 1 else 0.0) if est != "mc" else np.nan,
                        "mse": mse,
                    }
                )
    return pd.DataFrame(rows)


def test_pooled_bias_share_is_the_median_of_bias_over_mse_and_clips_outliers_to_the_axis():
    from gradvar.report.plots import SHARE_AXIS, bias_share_pooled

    summary = measured_summary()
    verdicts = staged_verdicts({f"m{s}": [(500, 0.5)] for s in range(3)})
    fig = bias_share_pooled(summary, verdicts)
    ax = fig.axes[0]
    hopg = next(line for line in ax.get_lines() if line.get_label().startswith("hopg"))
    # shares 0.25, 0.75 and 10: the median 0.75; the outlier drawn at the axis' edge
    assert list(hopg.get_xdata()) == [0.5] and list(hopg.get_ydata()) == pytest.approx([0.75])
    points = np.concatenate([c.get_offsets() for c in ax.collections if isinstance(c, Scatter)])
    assert sorted(points[:, 1]) == pytest.approx([0.25, 0.25, 0.75, 0.75] + [SHARE_AXIS[1]] * 2)


def decomposition_rows(unit: str = "transitions") -> pd.DataFrame:
    rows = []
    # one measurement, two checkpoints: gap 2 over term 4 at the first (0.5), gap 100 over
    # term 1 at the second (outside the axis); another with a term of 0: left out
    for m, step, gap, term in (("a", 100, 2.0, 4.0), ("a", 1000, 100.0, 1.0), ("c", 100, 0, 0)):
        for name, value in (("oracle_variance_gap", gap), ("state_sampling_term", term)):
            rows.append(
                {
                    "env": "e",
                    "agent": "asym-ac",
                    "critics": "fitted",
                    "seed": 0,
                    "measurement": m,
                    "unit": unit,
                    "form": "q",
                    "checkpoint_steps": step,
                    "term": name,
                    "value": value,
                    "lo": value - 1.0,
                    "hi": value + 1.0,
                }
            )
    return pd.DataFrame(rows)


def test_pooled_decomposition_is_the_gap_over_the_term_per_checkpoint_and_transition():
    from gradvar.report.plots import RATIO_AXIS, decomposition_pooled

    verdicts = staged_verdicts({"a": [(100, 0.1), (1000, 1.0)], "c": [(100, 0.1)]})
    fig = decomposition_pooled(decomposition_rows(), verdicts)
    ax = fig.axes[0]
    drawn = {
        c.get_label(): c.get_offsets().ravel().tolist()
        for c in ax.collections
        if isinstance(c, Scatter)
    }
    # each checkpoint at its own stage, never averaged with the other
    assert drawn["a checkpoint"] == pytest.approx([0.1, 0.5])  # (stage, ratio)
    assert drawn["outside the axis"] == pytest.approx([1.0, RATIO_AXIS[1]])
    assert any("1 checkpoint(s) with a state-sampling term of 0" in t.get_text() for t in fig.texts)
    # per episode theory predicts no value: nothing drawn
    fig = decomposition_pooled(decomposition_rows("episodes"), verdicts)
    assert not [c for c in fig.axes[0].collections if isinstance(c, Scatter)]


def test_training_gradients_draw_the_mean_square_ratio_beside_the_return():
    from gradvar.report.plots import training_gradients

    bins = []
    for seed, shpg_sq in ((0, 2.0), (1, 8.0)):  # ratios 2 and 8: geometric mean 4
        for k in range(3):
            bins.append(
                {
                    "env": "e",
                    "variant": "asym-ac",
                    "run": f"r{seed}",
                    "kind": "train",
                    "bin": k,
                    "env_steps": (k + 1) * 10_000,
                    "hopg_sq": 1.0,
                    "shpg_sq": shpg_sq,
                    "cos_hopg_shpg": 0.5,
                }
            )
    curves = pd.DataFrame(
        {"env": "e", "variant": "asym-ac", "env_steps": [0, 30_000], "mean": 0.0, "sd": 0.0, "n": 2}
    )
    fig = training_gradients(pd.DataFrame(bins), curves)
    ret, ratio = fig.axes[0], fig.axes[1]
    assert ret.get_title().endswith("return") and len(fig.axes) == 4
    (line,) = [li for li in ratio.get_lines() if li.get_label().startswith("E||g_SHPG||")]
    assert list(line.get_ydata()) == pytest.approx([4.0, 4.0, 4.0])
    assert ratio.get_yscale() == "log"


def test_pooled_variance_ratios_never_mix_training_configs():
    from gradvar.report import results as gr
    from gradvar.report.plots import variance_ratios_pooled

    one = verdicts_two_seeds()
    other = one.assign(training="actor_lr=0.1", measurement=one["measurement"] + "-b")
    verdicts = pd.concat([one, other], ignore_index=True)
    fig = variance_ratios_pooled(verdicts, gr.across_seeds(verdicts))
    panels = [ax for ax in fig.axes if ax.get_visible()]
    assert len(panels) == 2
    for ax in panels:  # 2 seeds x 2 stages, learned and oracle: its own 8 points, no more
        scattered = [c for c in ax.collections if isinstance(c, Scatter)]
        assert sum(len(c.get_offsets()) for c in scattered) == 8


def test_learning_curves_tell_the_ais_agent_apart_by_its_line_style():
    from gradvar.report.plots import learning_curves

    curves = pd.concat(
        pd.DataFrame(
            {
                "env": "e",
                "variant": v,
                "env_steps": [0, 1],
                "mean": 0.0,
                "sd": 0.0,
                "n": 2,
                "ci_lo": 0.0,
                "ci_hi": 0.0,
            }
        )
        for v in ("asym-ac", "asym-ac-ais")
    )
    ax = learning_curves(curves).axes[0]
    styles = {line.get_label().split(" (")[0]: line.get_linestyle() for line in ax.get_lines()}
    assert styles["asym-ac"] == "-" and styles["asym-ac-ais"] == "-."


def test_critic_losses_of_an_export_say_over_how_many_runs_each_curve_is():
    """An export's binned curves carry the critics' losses since 0.6.1: the losses of the runs
    that have them are drawn, and each legend entry counts its runs (older exports' runs, with
    no losses, are not silently in a mean that excludes them)."""
    from gradvar.report import plots
    from gradvar.report import results as gr

    rows = []
    for run, loss in (("dataset:a", 2.0), ("dataset:b", 4.0), ("dataset:old", None)):
        for steps in (10, 20, 30):
            rows.append(
                {
                    "kind": "train",
                    "env": "cleaner",
                    "agent": "asym-ac",
                    "variant": "asym-ac",
                    "run": run,
                    "env_steps": steps,
                    "critic_loss": loss,
                    "shadow_loss": None if loss is None else 10 * loss,
                }
            )
    losses = gr.critic_losses(pd.DataFrame(rows))
    assert set(losses["run"]) == {"dataset:a", "dataset:b"}
    curves = gr.seed_curves(losses, "loss", ["env", "variant", "critic", "role"], smooth=0.0)
    agent = curves[curves["role"] == "agent"]
    assert agent["mean"].to_numpy() == pytest.approx(3.0) and set(agent["n"]) == {2}
    fig = plots.critic_losses(curves)
    labels = sorted(t.get_text() for t in fig.axes[0].get_legend().get_texts())
    assert labels == ["V(h) (shadow, 2 runs)", "V(h,s) (agent, 2 runs)"]
