"""The training loss on hand-made batches: onset weighting and the per-branch (teacher) switching loss."""

from __future__ import annotations

import math

import numpy as np
import torch
from torch.nn import functional as F

from stipgraph.graphmodel.settings.config import CrossingTrainConfig
from stipgraph.graphmodel.models.layers import switching_branch_logits, switching_logits
from stipgraph.graphmodel.tasks.crossing import WindowLoss

B, T, K, N_AUX = 4, 3, 5, 5


class FixedTargets:
    """What WindowLoss reads from a training set: balanced targets, so every pos_weight is 1."""

    def future_targets(self):
        return np.array([[0, 1]] * 4)

    def observed_targets(self):
        return np.array([[0, 1]] * 4), np.ones((4, 2), bool)


def loss_of(**settings):
    cfg = CrossingTrainConfig(cache="c.h5", out="run", observed_weight=0.0, aux_weight=0.0, **settings)
    return WindowLoss(cfg, FixedTargets())


def batch(last_observed=(0, 0, 1, 1)):
    rng = np.random.default_rng(0)
    observed = np.zeros((B, T), np.float32)
    observed[:, -1] = last_observed
    return {
        "future": torch.as_tensor(rng.integers(0, 2, (B, K)).astype(np.float32)),
        "observed": torch.as_tensor(observed),
        "observed_mask": torch.ones(B, T, dtype=torch.bool),
        "aux": torch.zeros(B, T, N_AUX), "aux_mask": torch.zeros(B, T, N_AUX, dtype=torch.bool),
        "label": torch.zeros(B), "onset": torch.as_tensor(np.asarray(last_observed) == 0),
    }


def outputs(seed=1, switching=False):
    generator = torch.Generator().manual_seed(seed)
    out = {"future_logits": torch.randn(B, K, generator=generator, requires_grad=True),
           "observed_logits": torch.randn(B, T, generator=generator),
           "aux_logits": torch.randn(B, T, N_AUX, generator=generator)}
    if switching:
        out["now_logits"] = torch.randn(B, 1, generator=generator, requires_grad=True)
        out["hazard_logits"] = torch.randn(B, K, 2, generator=generator, requires_grad=True)
        out["future_logits"] = switching_logits(out["now_logits"], out["hazard_logits"])
    return out


def test_onset_weight_counts_each_onset_window_w_times():
    data, out = batch(), outputs()
    per_element = F.binary_cross_entropy_with_logits(out["future_logits"], data["future"], reduction="none")
    plain = loss_of(onset_weight=1.0)(out, data).detach()
    torch.testing.assert_close(plain, per_element.mean().detach())
    weighted = loss_of(onset_weight=3.0)(out, data).detach()
    weights = torch.tensor([3.0, 3.0, 1.0, 1.0])[:, None]
    torch.testing.assert_close(weighted, ((per_element * weights).sum() / (weights.sum() * K)).detach())
    assert not math.isclose(weighted.item(), plain.item())


def test_branch_logits_recombine_into_the_switching_mixture():
    generator = torch.Generator().manual_seed(2)
    now, hazards = torch.randn(B, 1, generator=generator), torch.randn(B, K, 2, generator=generator)
    started, stayed = switching_branch_logits(hazards)
    s = torch.sigmoid(now)
    mixed = s * torch.sigmoid(stayed) + (1 - s) * torch.sigmoid(started)
    torch.testing.assert_close(torch.sigmoid(switching_logits(now, hazards)), mixed, atol=1e-5, rtol=1e-4)


def test_teacher_loss_trains_each_branch_on_its_own_windows():
    data = batch(last_observed=(0, 0, 1, 1))
    out = outputs(switching=True)
    loss = loss_of(onset_weight=1.0, switching_loss="teacher")(out, data)
    loss.backward()
    grad = out["hazard_logits"].grad  # (B, K, 2): [..., 0] start hazard, [..., 1] stop hazard
    assert grad[:2, :, 0].abs().sum() > 0 and grad[:2, :, 1].abs().sum() == 0  # not crossing: start only
    assert grad[2:, :, 1].abs().sum() > 0 and grad[2:, :, 0].abs().sum() == 0  # crossing: stop only
    started, stayed = switching_branch_logits(out["hazard_logits"].detach())
    now = out["now_logits"].detach().squeeze(-1)
    expected = (F.binary_cross_entropy_with_logits(started[:2], data["future"][:2])
                + F.binary_cross_entropy_with_logits(stayed[2:], data["future"][2:])
                + F.binary_cross_entropy_with_logits(now, data["observed"][:, -1]))
    torch.testing.assert_close(loss.detach(), expected)
    mixed = loss_of(onset_weight=1.0, switching_loss="mixed")(outputs(switching=True), data)
    assert not math.isclose(mixed.item(), expected.item())
    weighted = loss_of(onset_weight=3.0, switching_loss="teacher")(outputs(switching=True), data).detach()
    start_term = F.binary_cross_entropy_with_logits(started[:2], data["future"][:2])
    torch.testing.assert_close(weighted, expected + 2.0 * start_term)  # the start branch's term counts 3 times


def test_teacher_loss_trains_the_start_branch_of_a_window_whose_last_state_is_unknown():
    data = batch(last_observed=(0, 0, 1, 1))
    data["observed_mask"][3, -1] = False  # a bystander of the benchmark's all set: no behaviour label
    out = outputs(switching=True)
    loss = loss_of(onset_weight=1.0, switching_loss="teacher")(out, data)
    loss.backward()
    grad = out["hazard_logits"].grad
    assert grad[3, :, 0].abs().sum() > 0 and grad[3, :, 1].abs().sum() == 0  # as not crossing: start branch
    assert out["now_logits"].grad[3].abs().sum() == 0  # the now logit has no label to learn
    started, stayed = switching_branch_logits(out["hazard_logits"].detach())
    now = out["now_logits"].detach().squeeze(-1)
    onset = torch.tensor([0, 1, 3])
    expected = (F.binary_cross_entropy_with_logits(started[onset], data["future"][onset])
                + F.binary_cross_entropy_with_logits(stayed[2:3], data["future"][2:3])
                + F.binary_cross_entropy_with_logits(now[:3], data["observed"][:3, -1]))
    torch.testing.assert_close(loss.detach(), expected)
