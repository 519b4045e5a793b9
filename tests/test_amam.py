"""AMAM: gradient reversal (exact), the domain classifier, L_d, and the reversed sign upstream."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F
from torch import nn

from b23d.model.amam import AMAM, DomainClassifier, GradientReversal, domain_loss, reverse_gradient

D = 32


def _feats(ni: int = 12, np_: int = 7, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    return torch.randn(ni, D, generator=g), torch.randn(np_, D, generator=g) + 1.0


# ----------------------------------------------------------------------------- gradient reversal


def test_grl_is_identity_forward_and_minus_lambda_backward_exactly() -> None:
    x = torch.randn(5, D, requires_grad=True)
    upstream = torch.randn(5, D)
    y = GradientReversal(0.03)(x)
    assert torch.equal(y, x)
    y.backward(upstream)
    assert torch.equal(x.grad, -0.03 * upstream)


def test_reverse_gradient_function_with_lambda_one() -> None:
    x = torch.randn(3, requires_grad=True)
    (reverse_gradient(x, 1.0) * torch.tensor([1.0, 2.0, 3.0])).sum().backward()
    assert torch.equal(x.grad, torch.tensor([-1.0, -2.0, -3.0]))


# ----------------------------------------------------------------------------- classifier and loss


def test_classifier_is_three_linear_layers_128_64_2() -> None:
    linear = [m for m in DomainClassifier(256).modules() if isinstance(m, nn.Linear)]
    assert [(m.in_features, m.out_features) for m in linear] == [(256, 128), (128, 64), (64, 2)]


def test_output_shapes_labels_and_accuracy() -> None:
    torch.manual_seed(0)
    amam = AMAM(D)
    img, pts = _feats()
    out = amam(img, pts)
    assert out.logits.shape == (19, 2)
    assert out.labels.dtype == torch.long
    assert torch.equal(out.labels, torch.tensor([1] * 12 + [0] * 7))
    expected = (out.logits.argmax(-1) == out.labels).float().mean()
    assert out.accuracy.dtype == torch.float32 and torch.equal(out.accuracy, expected)
    assert not out.accuracy.requires_grad


def test_domain_loss_is_the_papers_binary_cross_entropy() -> None:
    logits, labels = torch.randn(19, 2), torch.randint(0, 2, (19,))
    d = logits.softmax(-1)[:, 1]  # predicted probability of "image"
    y = labels.float()
    binary = -(y * d.log() + (1 - y) * (1 - d).log()).mean()
    torch.testing.assert_close(domain_loss(logits, labels), binary)
    torch.testing.assert_close(domain_loss(logits, labels), F.cross_entropy(logits, labels))


def test_classifier_learns_to_separate_the_modalities() -> None:
    torch.manual_seed(0)
    amam = AMAM(D)
    optimizer = torch.optim.Adam(amam.parameters(), lr=1e-2)
    img, pts = _feats(64, 64)
    losses = []
    for _ in range(30):
        optimizer.zero_grad()
        out = amam(img, pts)
        loss = domain_loss(out.logits, out.labels)
        loss.backward()
        optimizer.step()
        losses.append(loss.item())
    assert losses[-1] < 0.5 * losses[0]
    assert amam(img, pts).accuracy.item() > 0.9


# ----------------------------------------------------------------------------- gradients upstream


def test_upstream_gradient_is_reversed_and_scaled_classifier_gradient_is_not() -> None:
    torch.manual_seed(0)
    upstream = nn.Linear(D, D)  # stands in for the backbone / transformer
    amam = AMAM(D, grl_lambda=0.1)
    img, pts = _feats()

    out = amam(upstream(img), upstream(pts))
    domain_loss(out.logits, out.labels).backward()
    reversed_grad = upstream.weight.grad.clone()
    classifier_grad = [p.grad.clone() for p in amam.classifier.parameters()]

    upstream.zero_grad()
    amam.zero_grad()
    feats = torch.cat([upstream(img), upstream(pts)])
    domain_loss(amam.classifier(feats), out.labels).backward()  # the same loss without the GRL

    assert reversed_grad.abs().sum() > 0
    torch.testing.assert_close(reversed_grad, -0.1 * upstream.weight.grad)
    for ours, plain in zip(classifier_grad, amam.classifier.parameters(), strict=True):
        torch.testing.assert_close(ours, plain.grad)


# ----------------------------------------------------------------------------- edge cases


def test_no_points_gives_only_image_labels() -> None:
    out = AMAM(D)(torch.randn(4, D), torch.zeros(0, D))
    assert out.logits.shape == (4, 2) and torch.equal(out.labels, torch.ones(4, dtype=torch.long))


def test_custom_hidden_widths() -> None:
    linear = [m for m in DomainClassifier(D, (16,)).modules() if isinstance(m, nn.Linear)]
    assert [m.out_features for m in linear] == [16, 2]


@pytest.mark.parametrize("lam", [0.001, 0.003, 0.01])
def test_grl_lambda_is_kept(lam: float) -> None:
    assert AMAM(D, grl_lambda=lam).grl.lambda_ == lam


def test_runs_on_the_inputs_device() -> None:
    # The meta device fails on any tensor created on the CPU behind the input's back.
    out = AMAM(D).to("meta")(*(x.to("meta") for x in _feats()))
    assert out.labels.device.type == out.accuracy.device.type == "meta"
