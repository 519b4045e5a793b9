"""The collapse meter on hand-made features whose cosines are known."""

from __future__ import annotations

import math

import pytest
import torch

from b23d.collapse import CollapseMeter, collapse_meter, mean_meter


def test_collapsed_features_read_as_collapsed():
    # Every pixel the same vector u, every point the same v, cos(u, v) = 0.5.
    pixels = torch.tensor([[1.0, 0.0]]).repeat(50, 1)
    points = torch.tensor([[0.5, math.sqrt(3) / 2]]).repeat(40, 1) * 3.0  # scale does not matter
    index = torch.arange(40)
    meter = collapse_meter(pixels, points, index, index)
    assert meter.pixel_pixel == pytest.approx(1.0)
    assert meter.point_point == pytest.approx(1.0)
    assert meter.pixel_point == pytest.approx(0.5)
    assert meter.pixel_point_gt == pytest.approx(0.5)
    assert meter.gap == pytest.approx(0.0, abs=1e-6)


def test_discriminative_features_read_as_discriminative():
    # Correspondence g: pixel g and point g share the one-hot e_g; distinct ones are orthogonal.
    eye = torch.eye(64)
    pixels = torch.cat([eye, torch.zeros(10, 64) + 0.1])  # extra pixels without a correspondence
    meter = collapse_meter(pixels, eye, torch.arange(64), torch.arange(64))
    assert meter.pixel_point_gt == pytest.approx(1.0)
    assert meter.pixel_pixel == pytest.approx(0.0)
    assert meter.point_point == pytest.approx(0.0)
    assert meter.pixel_point == pytest.approx(0.0)  # random pairs never pair a row with itself
    assert meter.gap == pytest.approx(1.0)


def test_points_sharing_a_pixel_are_not_a_pixel_pair():
    # Three points project to pixel 0: pixel-pixel pairs are drawn among distinct pixels only.
    pixels = torch.tensor([[1.0, 0.0], [0.0, 1.0]])
    points = torch.tensor([[1.0, 0.0], [1.0, 0.0], [1.0, 0.0], [0.0, 1.0]])
    meter = collapse_meter(pixels, points, torch.tensor([0, 0, 0, 1]), torch.arange(4))
    assert meter.pixel_pixel == pytest.approx(0.0)  # pixel 0 with pixel 1, never with itself


def test_one_correspondence_leaves_random_figures_undefined():
    meter = collapse_meter(torch.eye(3), torch.eye(3), torch.tensor([1]), torch.tensor([1]))
    assert math.isnan(meter.pixel_pixel) and math.isnan(meter.pixel_point)
    assert meter.pixel_point_gt == pytest.approx(1.0)


def test_mean_meter_ignores_undefined_figures_and_counts_pairs():
    a = CollapseMeter(0.2, 0.4, float("nan"), 0.8)
    b = CollapseMeter(0.4, 0.6, 0.1, 0.6)
    mean = mean_meter([a, b])
    assert (mean.pixel_pixel, mean.point_point, mean.pixel_point, mean.pixel_point_gt) == pytest.approx(
        (0.3, 0.5, 0.1, 0.7)
    )
    assert mean.pairs == 2 and mean.to_dict()["gap"] == pytest.approx(0.6)


def test_bad_shapes_are_refused():
    with pytest.raises(ValueError, match="channels"):
        collapse_meter(torch.zeros(4, 3), torch.zeros(4, 2), torch.arange(2), torch.arange(2))
    with pytest.raises(ValueError, match="paired"):
        collapse_meter(torch.zeros(4, 3), torch.zeros(4, 3), torch.arange(2), torch.arange(3))
