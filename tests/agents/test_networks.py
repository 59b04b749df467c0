"""The hand-written GRU equals nn.GRU, steps equal the sequence, and the init is as documented."""

import math

import torch
from torch import nn

import agents
from agents.config import resolve
from agents.networks import GRU, apply_to_parts, mlp


def test_gru_paths_agree_with_each_other():
    torch.manual_seed(0)
    gru = GRU(7, 16)
    x = torch.randn(5, 11, 7)
    out = gru(x)
    assert torch.allclose(gru.unrolled(x), out, atol=1e-6)
    h = torch.zeros(5, 16)
    for t in range(11):
        h = gru.step(x[:, t], h)
        assert torch.allclose(h, out[:, t], atol=1e-6)


def test_gru_has_torch_default_init():
    torch.manual_seed(0)
    gru = GRU(7, 64)
    bound = 1 / math.sqrt(64)
    for p in gru.parameters():
        assert p.abs().max() <= bound and p.abs().max() > 0.9 * bound


def test_gru_vmaps_over_episodes():
    torch.manual_seed(1)
    gru = GRU(3, 8)
    x = torch.randn(4, 6, 3)
    batched = torch.func.vmap(gru.unrolled)(x)
    assert torch.allclose(batched, gru(x), atol=1e-6)


def test_mlp_init_xavier_gains_and_zero_bias():
    torch.manual_seed(2)
    net = mlp(128, (512, 256), 4)
    layers = [m for m in net if isinstance(m, nn.Linear)]
    assert [tuple(l.weight.shape) for l in layers] == [(512, 128), (256, 512), (4, 256)]
    for layer, gain in zip(layers, (math.sqrt(2), math.sqrt(2), 1.0)):
        fan_in, fan_out = layer.weight.shape[1], layer.weight.shape[0]
        expect_std = gain * math.sqrt(2.0 / (fan_in + fan_out))
        assert abs(layer.weight.std().item() - expect_std) < 0.15 * expect_std
        assert torch.all(layer.bias == 0)


def test_gru_sequence_backward_equals_autograd_through_nn_gru():
    """The hand-written BPTT against autograd through nn.GRU, in float64, T = 1 included."""
    torch.manual_seed(3)
    gru = GRU(5, 8).double()
    rnn = gru.rnn
    params = (rnn.weight_ih_l0, rnn.weight_hh_l0, rnn.bias_ih_l0, rnn.bias_hh_l0)
    for B, T in [(1, 1), (1, 9), (4, 6)]:
        x = torch.randn(B, T, 5, dtype=torch.float64, requires_grad=True)
        w = torch.randn(B, T, 8, dtype=torch.float64)
        mine = torch.autograd.grad((gru(x) * w).sum(), (x, *params))
        ref = torch.autograd.grad((rnn(x)[0] * w).sum(), (x, *params))
        for a, b in zip(mine, ref):
            assert torch.allclose(a, b, atol=1e-12, rtol=1e-10)
    # and against finite differences, so that the two cannot share a mistake
    x = torch.randn(2, 4, 5, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda x, *p: gru(x), (x, *params))


def test_apply_to_parts_equals_the_concatenation_with_constant_parts_left_out():
    torch.manual_seed(0)
    net = mlp(7 + 5, (16, 8), 3)
    learned = torch.randn(4, 6, 7, requires_grad=True)
    state = torch.randn(4, 6, 5)
    want = net(torch.cat([learned, state], dim=-1))
    want_grads = torch.autograd.grad(want.square().sum(), [learned, *net.parameters()])
    got = apply_to_parts(net, [learned, state], [False, True])
    got_grads = torch.autograd.grad(got.square().sum(), [learned, *net.parameters()])
    torch.testing.assert_close(got, want)
    for g, w in zip(got_grads, want_grads):
        torch.testing.assert_close(g, w)
    assert not state.requires_grad


def test_raw_box_states_are_fixed_learned_embeddings_are_not():
    cleaner = agents.build_agent(resolve("cleaner", "asym-ac-ais"))
    hh = agents.build_agent(resolve("heavenhell-3", "asym-ac-ais"))
    assert cleaner.critic.state_encoder_fixed and cleaner.ais.state_fixed
    assert not hh.critic.state_encoder_fixed and not hh.ais.state_fixed
