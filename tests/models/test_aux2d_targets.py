"""The 2D auxiliary head's GT boxes: the 2D boxes of the projected 3D boxes (the
authors', ``model.aux_2d.targets: projected``) or the label's (``label``)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from mononerd.config import Aux2DConfig, load_config
from mononerd.geometry import Camera, boxes_to_2d
from mononerd.models.aux2d import Aux2DHead, level_anchors, projected_boxes_2d

P2 = np.array([[700.0, 0.0, 600.0, 45.0], [0.0, 700.0, 170.0, -0.3], [0.0, 0.0, 1.0, 0.005]])


def _authors_boxes(boxes, P, hw, size=7):
    """The authors' grid-of-points definition, in float64 with loops."""
    out = []
    lin = np.linspace(-0.5, 0.5, size)
    for x, y, z, h, w, l, ry in boxes:
        uvs = []
        for a in lin:
            for b in lin:
                for c in lin:
                    # local (length a, height b, width c), bottom centre; rotation about y
                    px = x + a * l * np.cos(ry) + c * w * np.sin(ry)
                    pz = z - a * l * np.sin(ry) + c * w * np.cos(ry)
                    py = y + b * h - 0.5 * h
                    if pz > 0:
                        hom = P @ np.array([px, py, pz, 1.0])
                        uvs.append(hom[:2] / pz)
        uvs = np.array(uvs)
        box = np.concatenate([uvs.min(0), uvs.max(0)])
        box[[0, 2]] = box[[0, 2]].clip(0, hw[1] - 1)
        box[[1, 3]] = box[[1, 3]].clip(0, hw[0] - 1)
        out.append(box)
    return np.array(out)


def test_projected_boxes_match_the_authors_definition():
    boxes = np.array([[1.0, 1.6, 12.0, 1.5, 1.6, 3.9, 0.3],     # in view
                      [-9.0, 1.7, 8.0, 1.5, 1.6, 4.2, 1.2],     # leaves the image on the left
                      [3.0, 1.6, 0.5, 1.5, 1.6, 4.0, 0.1]])     # straddles the camera plane
    hw = (320, 1216)
    got, valid = projected_boxes_2d(torch.tensor(boxes), torch.tensor(P2), hw)
    assert valid.all()
    np.testing.assert_allclose(got.numpy(), _authors_boxes(boxes, P2, hw), rtol=1e-9, atol=1e-9)
    # wholly in front: the box of the 8 corners (the geometry module's, with P2[2, 3] = 0)
    P0 = P2.copy()
    P0[2, 3] = 0.0
    corner_box, ok = boxes_to_2d(P0, boxes[:2], hw)
    got0, _ = projected_boxes_2d(torch.tensor(boxes[:2]), torch.tensor(P0), hw)
    np.testing.assert_allclose(got0.numpy(), corner_box, rtol=1e-9, atol=1e-9)
    # float32 as in training
    got32, _ = projected_boxes_2d(torch.tensor(boxes, dtype=torch.float32),
                                  torch.tensor(P2, dtype=torch.float32), hw)
    np.testing.assert_allclose(got32.numpy(), _authors_boxes(boxes, P2, hw), atol=2e-3)


def test_a_box_behind_the_camera_is_not_valid():
    boxes = torch.tensor([[0.0, 1.6, -10.0, 1.5, 1.6, 3.9, 0.0]], dtype=torch.float64)
    got, valid = projected_boxes_2d(boxes, torch.tensor(P2), (320, 1216))
    assert not valid.any() and (got == 0).all()


def _outputs(head, size):
    h, w = size
    C = head.num_classes
    return {"cls": [torch.zeros(1, C, h, w)], "box": [torch.zeros(1, 4 * C, h, w)],
            "centerness": [torch.zeros(1, 1, h, w)],
            "anchors": level_anchors([size], [4], head.cfg.anchor_scale)}


def test_the_loss_uses_the_configured_targets():
    P = torch.tensor([[60.0, 0, 48, 0], [0, 60.0, 16, 0], [0, 0, 1, 0]])
    cam = torch.tensor([[[0.0, 1.0, 8.0, 1.5, 1.6, 3.9, 0.4],
                         [1.0, 1.0, -5.0, 1.5, 1.6, 3.9, 0.0]]])   # the 2nd is behind
    camera = Camera(P[None], input_shape=torch.tensor([[32, 96]]))
    batch = {"gt_boxes_cam": cam, "camera": camera, "gt_classes": torch.tensor([[1, 1]]),
             "gt_boxes_2d": torch.tensor([[[70.0, 2.0, 90.0, 30.0], [1.0, 1.0, 5.0, 5.0]]])}
    proj, valid = projected_boxes_2d(cam[0], P, (32, 96))
    assert valid.tolist() == [True, False]
    kw = dict(num_levels=1, anchor_scale=4.0, use_3d_center=True)
    projected = Aux2DHead(Aux2DConfig(**kw), 1, 8, sync_normalizer=False)
    label = Aux2DHead(Aux2DConfig(targets="label", **kw), 1, 8, sync_normalizer=False)
    out = _outputs(projected, (8, 24))
    _, t_proj = projected.loss(out, batch)
    same = dict(batch, gt_boxes_2d=proj[None, :1], gt_boxes_cam=cam[:, :1],
                gt_classes=torch.tensor([[1]]))
    _, t_same = label.loss(out, same)
    _, t_label = label.loss(out, batch)
    for k in t_proj:
        torch.testing.assert_close(t_proj[k], t_same[k])
    assert not torch.equal(t_proj["num_pos_2d"], t_label["num_pos_2d"]) or not torch.equal(
        t_proj["bbox_2d"], t_label["bbox_2d"])


def test_config_switch():
    assert load_config("kitti").model.aux_2d.targets == "projected"
    assert load_config("kitti", **{"model.aux_2d.targets": "label"}).model.aux_2d.targets == "label"
    with pytest.raises(ValueError, match="targets must be one of projected, label"):
        load_config("kitti", **{"model.aux_2d.targets": "boxes"})
