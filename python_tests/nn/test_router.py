import itertools

import pytest
import torch

from mode.nn import Routing, load_balancing_loss, select_experts


def test_eval_selection_is_topk_renormalised():
    probs = torch.tensor([[0.1, 0.5, 0.15, 0.25]])
    ids, w = select_experts(probs, 2, sample=False)
    assert ids.tolist() == [[1, 3]]
    torch.testing.assert_close(w, torch.tensor([[0.5 / 0.75, 0.25 / 0.75]]))


def test_training_draws_never_repeat_and_match_the_softmax():
    probs = torch.tensor([0.1, 0.4, 0.2, 0.3]).expand(200_000, 4)
    g = torch.Generator().manual_seed(1)
    ids, w = select_experts(probs, 2, sample=True, generator=g)
    assert (ids[:, 0] != ids[:, 1]).all()
    torch.testing.assert_close(w.sum(-1), torch.ones(200_000))
    # The first draw follows the softmax; inclusion follows sampling without replacement:
    # P(i chosen) = p_i + sum_{j != i} p_j p_i / (1 - p_j).
    p = probs[0].double()
    first = torch.bincount(ids[:, 0], minlength=4).double() / len(ids)
    inclusion = torch.zeros(4, dtype=torch.float64)
    for i, j in itertools.permutations(range(4), 2):
        inclusion[i] += p[j] * p[i] / (1 - p[j])
    inclusion += p
    chosen = torch.bincount(ids.flatten(), minlength=4).double() / len(ids)
    assert torch.allclose(first, p, atol=0.005)
    assert torch.allclose(chosen, inclusion, atol=0.005)


def test_weights_carry_gradient_to_probs():
    logits = torch.randn(5, 4, requires_grad=True)
    ids, w = select_experts(logits.softmax(-1), 2, sample=True)
    (w[:, 0] * torch.arange(5.0)).sum().backward()
    assert logits.grad is not None and logits.grad.abs().sum() > 0


def test_load_balancing_loss_hand_computed():
    # 4 tokens, E=3, k=1. Tokens 0,1,2 -> expert 0; token 3 -> expert 2.
    probs = torch.tensor([[0.6, 0.3, 0.1], [0.5, 0.2, 0.3], [0.7, 0.2, 0.1], [0.2, 0.2, 0.6]])
    ids = torch.tensor([[0], [0], [0], [2]])
    weights = torch.ones(4, 1)
    r = Routing(ids.view(1, 4, 1), weights.view(1, 4, 1), probs.view(1, 4, 3))
    f = torch.tensor([0.75, 0.0, 0.25])
    P = torch.tensor([2.0 / 4, 0.9 / 4, 1.1 / 4])
    expected = 3 * (f * P).sum()                        # = 3 * (0.375 + 0.06875) = 1.33125
    assert float(expected) == pytest.approx(1.33125)
    torch.testing.assert_close(load_balancing_loss(r), expected)
    # The authors' variant: P from the renormalised selected weights (here all 1).
    P_topk = torch.tensor([0.75, 0.0, 0.25])
    torch.testing.assert_close(load_balancing_loss(r, "topk"), 3 * (f * P_topk).sum())


def test_load_balancing_loss_is_minimal_at_uniform_routing():
    E, k, N = 4, 2, 12
    uniform_probs = torch.full((1, N, E), 1.0 / E)
    pairs = list(itertools.combinations(range(E), k))           # 6 pairs, each expert in 3
    ids = torch.tensor([pairs[i % 6] for i in range(N)]).view(1, N, k)
    uniform = load_balancing_loss(Routing(ids, torch.full((1, N, k), 0.5), uniform_probs))
    assert float(uniform) == pytest.approx(k)                   # f_i = k/E, P_i = 1/E
    # Noise routing gives every token of a sample the same probs p. With top-k, LB = E * (sum of
    # the k largest p_i) >= k (Chebyshev's sum inequality), with equality only at uniform p.
    g = torch.Generator().manual_seed(0)
    for _ in range(50):
        p = torch.randn(E, generator=g).mul(2).softmax(-1)
        probs = p.expand(1, N, E)
        sel, w = select_experts(probs, k, sample=False)
        assert load_balancing_loss(Routing(sel, w, probs)) > uniform + 1e-4
        # Sampled routing: f is the inclusion frequency, again similarly ordered with p.
        many = p.expand(1, 4000, E)
        sel, w = select_experts(many, k, sample=True, generator=g)
        assert load_balancing_loss(Routing(sel, w, many)) > uniform - 0.02
    collapsed = torch.tensor([0.97, 0.01, 0.01, 0.01]).expand(1, N, E)
    sel, w = select_experts(collapsed, k, sample=False)
    torch.testing.assert_close(load_balancing_loss(Routing(sel, w, collapsed)),
                               torch.tensor(E * (0.97 + 0.01)))
