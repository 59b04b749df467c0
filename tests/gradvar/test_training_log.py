"""`gradvar train --log-gradients`: the per-update HOPG/SHPG log (gradvar.measure.training_log).

Pins: one row per update through the real CLI, the reference columns exactly every K updates,
the logged norms and cosines against a plain-autograd recomputation from checkpoints, that the
logger changes nothing of the training (metrics and weights bit-identical), the resume
off-by-one (a crash after the log was written but before its checkpoint), for asym-ac, sym-ac
and asym-ac-ais (shared encoder).
"""

import importlib
import json
import math
from pathlib import Path

import pandas as pd
import pytest
import torch

import agents
from agents import checkpoint as ckpt
from agents.config import resolve
from agents.rollout import sample_episodes
from agents.train import build_agent, make_env
from gradvar.cli import main
from gradvar.measure.stats import cosine
from gradvar.measure.training_log import (
    COLUMNS,
    GradientLogger,
    reference_gradient,
    update_gradients,
)

torch.set_num_threads(1)

TIMING = ["wall_time", "steps_per_second"]
K = 2
TINY = dict(
    steps=800,
    episodes_per_update=4,
    hidden_size=16,
    embed_size=8,
    head_sizes=(32,),
    ais_hidden=16,
    max_episode_steps=40,
    checkpoint_every=3,
    eval_episodes=4,
    shadow_critic=True,
    log_gradients=True,
    log_gradients_ref_every=K,
    log_gradients_ref_episodes=16,
    q_estimator="td0",
)  # td0: the hand check below
SEED = 0


def tiny(agent: str):
    return resolve("heavenhell-3", agent, dict(TINY, seed=SEED))


def cli_args(agent: str, out: Path, log: bool = True) -> list[str]:
    args = [
        "train",
        "--env",
        "heavenhell-3",
        "--agent",
        agent,
        "--seed",
        str(SEED),
        "--steps",
        str(TINY["steps"]),
        "--out",
        str(out),
    ]
    for key in (
        "episodes_per_update",
        "hidden_size",
        "embed_size",
        "head_sizes",
        "ais_hidden",
        "max_episode_steps",
        "checkpoint_every",
        "eval_episodes",
        "log_gradients_ref_episodes",
        "q_estimator",
    ):
        value = list(TINY[key]) if key == "head_sizes" else TINY[key]
        args += ["--set", f"{key}={json.dumps(value)}"]
    if log:
        return args + ["--log-gradients", "--log-gradients-every", str(K)]
    return args + ["--shadow-critic"]


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """run(agent, log) -> the run dir, trained once per module through the real CLI."""
    done: dict[tuple[str, bool], Path] = {}

    def run(agent: str, log: bool = True) -> Path:
        if (agent, log) not in done:
            out = tmp_path_factory.mktemp(f"{agent}-{'log' if log else 'plain'}")
            assert main(cli_args(agent, out, log)) == 0
            done[agent, log] = out
        return done[agent, log]

    return run


def grads_of(run: Path) -> pd.DataFrame:
    return pd.read_parquet(run / "gradients.parquet")


def metrics(run: Path) -> pd.DataFrame:
    return pd.read_parquet(run / "metrics.parquet").drop(columns=TIMING)


def test_cli_logs_one_row_per_update_and_the_reference_every_k(runs):
    run = runs("asym-ac")
    stored = json.loads((run / "config.json").read_text())
    stored.pop("package_version")
    stored.pop("source_commit")
    stored.pop("machine")
    assert stored == json.loads(json.dumps(tiny("asym-ac").to_dict()))  # the flags' mapping
    g = grads_of(run)
    train_rows = metrics(run).query("kind == 'train'")
    assert list(g.columns) == list(COLUMNS)
    assert len(g) == len(train_rows) >= 5
    assert g["update"].tolist() == list(range(len(g)))
    # row u is the update metrics.parquet counts as u + 1, its env steps those before its batch
    assert g["env_steps"].tolist() == [0] + train_rows["env_steps"].tolist()[:-1]
    assert (g["agent_critic"] == "hs").all()
    for col in ("hopg_norm", "shpg_norm"):
        assert (g[col] > 0).all() and g[col].map(math.isfinite).all()
    assert g["cos_hopg_shpg"].between(-1, 1).all()
    ref = g["update"] % K == 0
    for col in ("cos_hopg_ref", "cos_shpg_ref", "ref_norm", "ref_split_half_cos", "ref_episodes"):
        assert g.loc[ref, col].notna().all(), col
        assert g.loc[~ref, col].isna().all(), col
    assert (g.loc[ref, "ref_episodes"] == 16).all()
    cosines = g.loc[ref, ["cos_hopg_ref", "cos_shpg_ref", "ref_split_half_cos"]]
    assert cosines.abs().le(1).all().all()


def test_flag_rules(runs, tmp_path, capsys):
    assert not (runs("asym-ac", log=False) / "gradients.parquet").exists()
    args = [a for a in cli_args("asym-ac", tmp_path / "x", log=False) if a != "--shadow-critic"]
    assert main(args + ["--log-gradients-every", "3"]) == 2
    assert "--log-gradients-every needs --log-gradients" in capsys.readouterr().err
    with pytest.raises(ValueError, match="hook"):  # agents.train still refuses without the hook
        agents.train(tiny("asym-ac"), tmp_path / "y")


@pytest.mark.parametrize("agent", ["asym-ac", "sym-ac", "asym-ac-ais"])
def test_logging_changes_nothing_of_the_training(runs, agent):
    logged, plain = runs(agent, log=True), runs(agent, log=False)
    assert len(grads_of(logged)) > 0
    pd.testing.assert_frame_equal(metrics(logged), metrics(plain))
    kept_a, kept_b = agents.list_checkpoints(logged), agents.list_checkpoints(plain)
    assert [s for s, _ in kept_a] == [s for s, _ in kept_b]
    for (_, pa), (_, pb) in zip(
        kept_a + [(0, logged / "checkpoints" / "latest.pt")],
        kept_b + [(0, plain / "checkpoints" / "latest.pt")],
    ):
        a, b = ckpt.load(pa), ckpt.load(pb)
        assert all(torch.equal(a["agent"][k], b["agent"][k]) for k in a["agent"])
        assert torch.equal(a["action_rng"], b["action_rng"]) and a["env_rng"] == b["env_rng"]


# --- independent recomputation ---------------------------------------------------------------


def td0_advantages(batch, values, gamma):
    """A_t = r_t + gamma V_{t+1} - V_t by hand (cut episodes bootstrap, terminated ones do not)."""
    adv = torch.zeros(batch.batch_size, batch.horizon)
    for i in range(batch.batch_size):
        L = int(batch.lengths[i])
        for t in range(L):
            boot = 0.0 if (t == L - 1 and bool(batch.terminated[i])) else float(values[i, t + 1])
            adv[i, t] = float(batch.rewards[i, t]) + gamma * boot - float(values[i, t])
    return adv


def mc_weights(batch, gamma):
    w = torch.zeros(batch.batch_size, batch.horizon)
    for i in range(batch.batch_size):
        g = 0.0
        for t in range(int(batch.lengths[i]) - 1, -1, -1):
            g = float(batch.rewards[i, t]) + gamma * g
            w[i, t] = gamma**t * g
    return w


def plain_grad(agent, batch, w):
    """grad of the loss mean_i sum_t w_t (-log pi), by .backward() on the actor's parameters."""
    agent.zero_grad(set_to_none=True)
    for p in agent.parameters():
        p.requires_grad_(True)
    logp, _ = agent.log_probs(batch)
    ((w * -logp) * batch.mask).sum(1).mean().backward()
    params = list(agent.actor_encoder.parameters()) + list(agent.policy.parameters())
    flat = torch.cat(
        [(torch.zeros_like(p) if p.grad is None else p.grad).reshape(-1) for p in params]
    ).clone()
    agent.zero_grad(set_to_none=True)
    return flat


@pytest.mark.parametrize("agent", ["asym-ac", "sym-ac", "asym-ac-ais"])
def test_logged_values_match_plain_autograd_from_checkpoints(runs, agent):
    run = runs(agent)
    cfg = tiny(agent)
    g = grads_of(run).set_index("update")
    checked = 0
    for _, path in agents.list_checkpoints(run):
        data = ckpt.load(path)
        counters = json.loads(data["counters"])
        u = counters["update"]
        if u not in g.index:  # the final milestone: no update follows
            continue
        net = build_agent(cfg)
        net.load_state_dict(data["agent"])
        env = make_env(cfg, cfg.episodes_per_update, seed=None)
        env.rng.bit_generator.state = json.loads(data["env_rng"])
        gen = torch.Generator()
        gen.set_state(data["action_rng"])
        batch = sample_episodes(env, net.policy_step, net.initial_hidden(env.num_envs), gen)
        row = g.loc[u]
        assert row["env_steps"] == counters["env_steps"]
        if u + 1 in g.index:  # it is the batch of update u
            assert batch.num_steps == g.loc[u + 1, "env_steps"] - row["env_steps"]
        with torch.no_grad():
            feats = net.actor_encoder(batch.prev_actions, batch.obs, batch.prev_rewards)
            crit_features = feats if net.critic.history is None else None
            v = {
                net.critic.kind: net.critic(batch, crit_features),
                net.shadow.kind: net.shadow(batch),
            }
        disc = cfg.gamma ** torch.arange(batch.horizon, dtype=torch.float32)
        hand = {
            name: plain_grad(net, batch, disc * td0_advantages(batch, v[kind], cfg.gamma))
            for name, kind in (("hopg", "h"), ("shpg", "hs"))
        }
        assert row["agent_critic"] == net.critic.kind == ("h" if agent == "sym-ac" else "hs")
        assert row["hopg_norm"] == pytest.approx(float(hand["hopg"].norm()), rel=1e-4)
        assert row["shpg_norm"] == pytest.approx(float(hand["shpg"].norm()), rel=1e-4)
        assert row["cos_hopg_shpg"] == pytest.approx(cosine(hand["hopg"], hand["shpg"]), abs=1e-4)
        # the logged vectors are the ascent directions: minus the loss gradients
        ours = update_gradients(net, batch, cfg)
        for name in hand:
            torch.testing.assert_close(ours[name], -hand[name], rtol=1e-4, atol=1e-6)
        if u % K == 0:
            g_ref, split_half, bank = reference_gradient(net, cfg, u)
            assert bank.batch_size == 16
            w = mc_weights(bank, cfg.gamma)
            hand_ref = -plain_grad(net, bank, w)
            first, second = bank.select(slice(0, 8)), bank.select(slice(8, 16))
            h1 = -plain_grad(net, first, w[:8, : first.horizon])
            h2 = -plain_grad(net, second, w[8:, : second.horizon])
            torch.testing.assert_close(g_ref, hand_ref, rtol=1e-4, atol=1e-6)
            assert row["ref_norm"] == pytest.approx(float(hand_ref.norm()), rel=1e-4)
            assert row["ref_split_half_cos"] == pytest.approx(cosine(h1, h2), abs=1e-4)
            assert row["cos_hopg_ref"] == pytest.approx(cosine(-hand["hopg"], hand_ref), abs=1e-4)
            assert row["cos_shpg_ref"] == pytest.approx(cosine(-hand["shpg"], hand_ref), abs=1e-4)
        checked += 1
    assert checked >= 2  # the initial milestone (a reference row) and at least one later one


# --- resume ----------------------------------------------------------------------------------


@pytest.mark.parametrize("seconds", [0.0, math.inf], ids=["file-every-checkpoint", "file-once"])
def test_resume_after_a_crash_gives_the_uninterrupted_log(
    runs, tmp_path, crash_on_write, monkeypatch, seconds
):
    # 0: gradients.parquet is rewritten with every checkpoint and the crash leaves it ahead of
    # latest.pt; inf: only the first checkpoint writes it, the newer rows travel in latest.pt
    monkeypatch.setattr(importlib.import_module("agents.rowlog"), "WRITE_SECONDS", seconds)
    full = runs("asym-ac")
    cfg = resolve("heavenhell-3", "asym-ac", dict(TINY, seed=SEED, checkpoint_every=1))
    out = tmp_path / "crashed"
    with pytest.raises(KeyboardInterrupt):
        agents.train(cfg, out, hooks=(GradientLogger(cfg), crash_on_write(4)))
    assert not (out / "DONE").exists()
    data = ckpt.load(out / "checkpoints" / "latest.pt")
    resumed_at = json.loads(data["counters"])["update"]
    assert resumed_at > 0
    assert data["gradients_rows"] + len(data["gradients_tail"]) == resumed_at
    if seconds == 0:
        assert grads_of(out)["update"].max() >= resumed_at  # rows the resume must drop
    else:
        assert len(grads_of(out)) < resumed_at  # rows only the checkpoint holds
    assert main(cli_args("asym-ac", out) + ["--set", "checkpoint_every=1", "--resume"]) == 0
    pd.testing.assert_frame_equal(grads_of(out), grads_of(full))
    pd.testing.assert_frame_equal(metrics(out), metrics(full))


def test_restore_keeps_exactly_the_updates_before_the_counter(runs):
    run = runs("asym-ac")
    full = grads_of(run)
    logger = GradientLogger(tiny("asym-ac"))
    logger.restore(run, 3)
    assert logger.frame()["update"].tolist() == [0, 1, 2]
    pd.testing.assert_frame_equal(logger.frame(), full.iloc[:3])
    logger.restore(run, 0)
    assert logger.frame().empty and list(logger.frame()) == list(COLUMNS)
    logger.restore(run / "nowhere", 5)
    assert logger.frame().empty


def test_binned_log_is_the_mean_square_norms_per_bin_and_keeps_the_references():
    from gradvar.measure.training_log import binned

    nan = float("nan")
    rows = pd.DataFrame(
        {
            "update": [0, 1, 2, 3],
            "env_steps": [0, 60, 100, 150],  # bins of 100: (0, 100] holds 0 too; (100, 200]
            "agent_critic": "h",
            "hopg_norm": [1.0, 3.0, 2.0, 2.0],
            "shpg_norm": [2.0, 2.0, 1.0, 3.0],
            "cos_hopg_shpg": [0.0, 1.0, 0.5, 0.5],
            "cos_hopg_ref": [0.3, nan, 0.4, nan],
            "cos_shpg_ref": [0.6, nan, 0.2, nan],
            "ref_norm": [1.0, nan, 1.0, nan],
            "ref_split_half_cos": [0.9, nan, 0.8, nan],
            "ref_episodes": [256.0, nan, 256.0, nan],
        }
    )
    out = binned(rows, bin_steps=100)
    train = out[out["kind"] == "train"]
    assert train["env_steps"].tolist() == [100, 150] and train["updates"].tolist() == [3, 1]
    assert train["bin"].tolist() == [0, 1]
    # mean squares, not squared means: (1 + 9 + 4) / 3, against ((1 + 3 + 2) / 3)^2 = 4
    assert train["hopg_sq"].tolist() == pytest.approx([14 / 3, 4.0])
    assert train["shpg_sq"].tolist() == pytest.approx([3.0, 9.0])
    assert train["cos_hopg_shpg"].tolist() == pytest.approx([0.5, 0.5])
    ref = out[out["kind"] == "ref"]
    assert ref["update"].tolist() == [0, 2] and ref["cos_shpg_ref"].tolist() == [0.6, 0.2]
    assert set(out["agent_critic"]) == {"h"}
    with pytest.raises(ValueError, match="bin_steps must be >= 1"):
        binned(rows, bin_steps=0)
