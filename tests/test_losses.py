"""Known-answer tests of the three DC2-Net losses (paper eqs. 2-6)."""
import itertools

import pytest
import torch

from dc2core.losses import DC2Loss, casewise_correlation_loss, margin_ranking_loss, mse_loss


def test_mse_known_answer():
    t = torch.zeros(2, 6)
    p = torch.ones(2, 6)
    p[0, 0] = 3.0
    assert mse_loss(p, t).item() == pytest.approx((9 + 11) / 12)


def test_correlation_perfect_affine_and_negated():
    t = torch.randn(10, 6, dtype=torch.float64, generator=torch.Generator().manual_seed(2))
    case = torch.zeros(10, dtype=torch.long)
    assert casewise_correlation_loss(t, t, case).item() == pytest.approx(0.0, abs=2e-3)
    assert casewise_correlation_loss(2 * t + 1, t, case).item() == pytest.approx(0.0, abs=2e-3)
    assert casewise_correlation_loss(-t, t, case).item() == pytest.approx(2.0, abs=2e-3)


def test_correlation_permutation_known_answer():
    """targets (1,2,3), predictions (1,3,2): r = 1/2 for every DOF, loss 0.5."""
    t = torch.tensor([1.0, 2.0, 3.0], dtype=torch.float64)[:, None].repeat(1, 6)
    p = torch.tensor([1.0, 3.0, 2.0], dtype=torch.float64)[:, None].repeat(1, 6)
    assert casewise_correlation_loss(p, t, torch.zeros(3, dtype=torch.long)).item() == pytest.approx(0.5, abs=2e-3)


def test_correlation_is_per_case_not_pooled():
    """Two cases at different offsets: pooled correlation would be ~1, case-wise it is -1."""
    base = torch.tensor([0.0, 1.0, 2.0], dtype=torch.float64)
    t = torch.cat([base, base + 10])[:, None].repeat(1, 6)
    p = torch.cat([-base, -base + 10])[:, None].repeat(1, 6)
    case = torch.tensor([5, 5, 5, 9, 9, 9])
    assert casewise_correlation_loss(p, t, case).item() == pytest.approx(2.0, abs=2e-3)
    assert casewise_correlation_loss(p, t, torch.zeros(6, dtype=torch.long)).item() < 0.2


def test_correlation_zero_variance_is_finite_with_finite_gradient():
    t = torch.randn(4, 6)
    p = torch.zeros(4, 6, requires_grad=True)
    loss = casewise_correlation_loss(p, t, torch.zeros(4, dtype=torch.long))
    loss.backward()
    assert loss.item() == pytest.approx(1.0)
    assert torch.isfinite(p.grad).all() and p.grad.abs().max() < 100
    t0 = torch.zeros(4, 6)
    assert torch.isfinite(casewise_correlation_loss(torch.randn(4, 6), t0, torch.zeros(4, dtype=torch.long)))


def test_correlation_ignores_single_segment_cases():
    t = 3 * torch.randn(5, 6, dtype=torch.float64, generator=torch.Generator().manual_seed(1))
    case = torch.tensor([0, 0, 0, 1, 2])
    p = t.clone()
    p[3:] = -100  # the lone segments of cases 1 and 2 do not count
    assert casewise_correlation_loss(p, t, case).item() == pytest.approx(0.0, abs=2e-3)
    lone = casewise_correlation_loss(t, t, torch.arange(5))
    assert lone.item() == 0.0


def test_margin_hand_computed():
    """labels 0, 1, 3 and 1-D features 0, 2, 1 (see the derivation in the test name's docstring):
    a=0: near 1, far 2: max(0, 2 - 1 + .25) = 1.25 (x2 orders); a=1: near 0, far 2: 1.25 (x2);
    a=2: near 1, far 0: max(0, 1 - 1 + .25) = .25 (x2). Mean 5.5 / 6."""
    th = torch.zeros(3, 6)
    th[:, 0] = torch.tensor([0.0, 1.0, 3.0])
    f = torch.tensor([[0.0], [2.0], [1.0]])
    assert margin_ranking_loss(f, th, margin=0.25).item() == pytest.approx(5.5 / 6, abs=1e-5)


def brute_margin(f, th, m):
    vals = []
    for a, j, k in itertools.permutations(range(len(f)), 3):
        alpha = torch.sign((th[a] - th[j]).norm() - (th[a] - th[k]).norm())
        if alpha == 0:
            continue
        vals.append(torch.relu(alpha * ((f[a] - f[k]).norm() - (f[a] - f[j]).norm()) + m))
    return torch.stack(vals).mean()


def test_margin_matches_triplet_enumeration():
    g = torch.Generator().manual_seed(0)
    f, th = torch.randn(7, 5, generator=g, dtype=torch.float64), torch.randn(7, 6, generator=g, dtype=torch.float64)
    assert margin_ranking_loss(f, th, margin=0.3).item() == pytest.approx(brute_margin(f, th, 0.3).item(), rel=1e-6)


def test_margin_zero_when_features_rank_like_labels():
    th = torch.zeros(4, 6)
    th[:, 0] = torch.tensor([0.0, 1.0, 2.0, 3.0])
    f = 10 * th[:, :1]  # feature distances = 10 x label distances: every non-tie differs by >= 10
    assert margin_ranking_loss(f, th).item() == 0.0
    assert margin_ranking_loss(-f, th).item() == 0.0  # only distances matter


def test_margin_edge_cases_and_gradient():
    assert margin_ranking_loss(torch.randn(2, 3), torch.randn(2, 6)).item() == 0.0
    same = torch.zeros(5, 6)  # all ties
    assert margin_ranking_loss(torch.randn(5, 3), same).item() == 0.0
    f = torch.zeros(4, 3, requires_grad=True)  # coincident features: finite gradient
    margin_ranking_loss(f, torch.randn(4, 6)).backward()
    assert torch.isfinite(f.grad).all()
    with pytest.raises(ValueError):
        margin_ranking_loss(torch.randn(4, 3), torch.randn(5, 6))


def test_total_weights_and_minimum_at_perfect_prediction():
    th = torch.randn(8, 6)
    case = torch.tensor([0, 0, 0, 0, 1, 1, 1, 1])
    f = torch.randn(8, 4)
    terms = DC2Loss(5, 1, 1, 0.25)(th + 0.1 * torch.randn(8, 6), f, th, case)
    assert terms.total.item() == pytest.approx(5 * terms.mse.item() + terms.corr.item() + terms.margin.item(), rel=1e-5)
    perfect = DC2Loss(5, 1, 0)(th, f, th, case)
    assert perfect.total.item() == pytest.approx(0.0, abs=5e-3)
    with pytest.raises(ValueError):
        DC2Loss(-1.0)


@pytest.mark.parametrize("bad", [(torch.zeros(3, 6), torch.zeros(4, 6)), (torch.zeros(6), torch.zeros(6))])
def test_bad_shapes_raise(bad):
    with pytest.raises(ValueError):
        mse_loss(*bad)
