"""Confidence rule and loss."""

import math

import pytest
import torch

from cider_pipeline.model import cider_loss, confidence_from_prob


@pytest.mark.parametrize("D", [2, 5, 8])
def test_confidence_of_a_delta_is_one(D):
    for j in range(D):
        prob = torch.zeros(1, D, 2, 3)
        prob[:, j] = 1.0
        conf = confidence_from_prob(prob)
        torch.testing.assert_close(conf, torch.ones(1, 2, 3), rtol=0, atol=1e-7)


def test_confidence_of_uniform_is_four_over_d():
    D = 16
    prob = torch.full((2, D, 3, 4), 1.0 / D)
    torch.testing.assert_close(confidence_from_prob(prob), torch.full((2, 3, 4), 4.0 / D), rtol=1e-6, atol=0)


def test_confidence_window_is_floor_k_minus_1_to_plus_2():
    D = 10
    prob = torch.tensor([0.0, 0.05, 0.1, 0.2, 0.25, 0.15, 0.1, 0.1, 0.05, 0.0]).view(1, D, 1, 1)
    k = (prob.view(-1) * torch.arange(D)).sum()          # 4.3 -> floor 4 -> ordinals 3..6
    assert math.floor(k) == 4
    expected = prob.view(-1)[3:7].sum()
    torch.testing.assert_close(confidence_from_prob(prob).view(()), expected)
    # an explicit ordinal selects its own window
    torch.testing.assert_close(confidence_from_prob(prob, torch.tensor([[[8.0]]])).view(()),
                               prob.view(-1)[7:10].sum())
    # at the upper end k = D-1 the window is 8..9 (+ nothing beyond)
    torch.testing.assert_close(confidence_from_prob(prob, torch.tensor([[[9.0]]])).view(()),
                               prob.view(-1)[8:10].sum())


def test_loss_masks_and_default_weights():
    gt = torch.tensor([[[1.0, 2.0], [0.0, float("nan")]]])     # only the first row is valid
    d1 = torch.tensor([[[1.5, 2.0], [100.0, 100.0]]])          # errors 0.5, 0
    d2 = torch.tensor([[[0.0, 3.0], [100.0, 100.0]]])          # errors 1, 1
    d3 = torch.tensor([[[1.0, 2.5], [100.0, 100.0]]])          # errors 0, 0.5
    total, per = cider_loss([d1, d2, d3], gt)
    torch.testing.assert_close(torch.stack(per), torch.tensor([0.25, 1.0, 0.25]))
    torch.testing.assert_close(total, torch.tensor(0.5 * 0.25 + 0.5 * 1.0 + 0.7 * 0.25))
    assert torch.isfinite(total)
    # two heads: the last two weights (0.5, 0.7)
    total2, _ = cider_loss([d2, d3], gt)
    torch.testing.assert_close(total2, torch.tensor(0.5 * 1.0 + 0.7 * 0.25))
    # explicit mask removes pixel (0, 1)
    mask = torch.tensor([[[True, False], [True, True]]])
    total3, per3 = cider_loss([d1], gt, mask=mask, weights=[2.0])
    torch.testing.assert_close(per3[0], torch.tensor(0.5))
    torch.testing.assert_close(total3, torch.tensor(1.0))


def test_loss_gradients_only_from_valid_pixels_and_empty_mask():
    gt = torch.tensor([[[1.0, 0.0]]])
    d = torch.tensor([[[3.0, 5.0]]], requires_grad=True)
    total, _ = cider_loss([d], gt, weights=[1.0])
    total.backward()
    torch.testing.assert_close(d.grad, torch.tensor([[[1.0, 0.0]]]))
    total0, _ = cider_loss([d], torch.zeros(1, 1, 2), weights=[1.0])
    assert total0.item() == 0.0


def test_loss_rejects_bad_arguments():
    gt = torch.ones(1, 2, 2)
    with pytest.raises(ValueError):
        cider_loss([gt] * 4, gt)
    with pytest.raises(ValueError):
        cider_loss([gt, gt], gt, weights=[1.0])
    with pytest.raises(ValueError):
        cider_loss([torch.ones(1, 3, 2)], gt)


# --- the confidence loss ------------------------------------------------------------------------

def test_confidence_targets_are_one_only_where_seen_textured_and_right():
    from cider_pipeline.model import confidence_targets
    k = torch.tensor([[[10.0, 10.0, 10.0, 10.0, 10.0, 10.0]]])
    k_gt = torch.tensor([[[10.5, 11.9, 12.1, 10.0, 10.0, 0.0]]])
    valid = torch.tensor([[[1, 1, 1, 1, 1, 0]]]).bool()
    visible = torch.tensor([[[1, 1, 1, 0, 1, 0]]]).bool()
    textured = torch.tensor([[[1, 1, 1, 1, 0, 0]]]).bool()
    background = torch.tensor([[[0, 0, 0, 0, 0, 1]]]).bool()
    target, sup = confidence_targets(k, k_gt, valid, visible, textured, background)
    # right (0.5 and 1.9 ordinals off), wrong (2.1 off), unseen, textureless, background
    assert target.tolist() == [[[True, True, False, False, False, False]]]
    assert sup.all()
    _, sup = confidence_targets(k, k_gt, valid, visible, textured, torch.zeros_like(background))
    assert sup.tolist() == [[[True] * 5 + [False]]]   # no depth and not background: no say


def test_confidence_loss_is_the_mean_bce_over_supervised_pixels():
    from cider_pipeline.model import confidence_loss
    conf = torch.tensor([[[0.9, 0.2, 0.5, 0.7]]])
    target = torch.tensor([[[1, 0, 1, 0]]]).bool()
    sup = torch.tensor([[[1, 1, 1, 0]]]).bool()
    expected = -(math.log(0.9) + math.log(0.8) + math.log(0.5)) / 3
    assert float(confidence_loss(conf, target, sup)) == pytest.approx(expected, rel=1e-5)
    assert float(confidence_loss(conf, target, torch.zeros_like(sup))) == 0.0


def test_confidence_loss_gradient_spreads_an_unseen_pixel_and_sharpens_a_right_one():
    from cider_pipeline.model import confidence_loss
    D = 16
    logits = torch.zeros(1, D, 1, 2)
    logits[0, 8] = 3.0
    logits.requires_grad_(True)
    target = torch.tensor([[[True, False]]])
    for _ in range(50):
        prob = torch.softmax(logits, 1)
        loss = confidence_loss(confidence_from_prob(prob), target, torch.ones_like(target))
        g, = torch.autograd.grad(loss, logits)
        with torch.no_grad():
            logits -= 1.0 * g
    conf = confidence_from_prob(torch.softmax(logits, 1))[0, 0]
    start = confidence_from_prob(torch.softmax(torch.where(torch.arange(D).view(1, D, 1, 1) == 8, 3.0, 0.0)
                                              .expand(1, D, 1, 2), 1))[0, 0]
    assert conf[0] > start[0] + 0.05 and conf[1] < start[1] - 0.2
