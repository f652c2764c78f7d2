"""The MonoNeRD detector, one module per section of the paper.

- :mod:`~mononerd.models.backbone`: dilated ResNet-34 + SPP/upconv neck (F_2D)
- :mod:`~mononerd.models.recompute`: recomputing a part's activations in the backward
  (``model.recompute``)
- :mod:`~mononerd.models.frustum`: position-aware frustum (QKV / Cat. lifting), the plane
  layout
- :mod:`~mononerd.models.fields`: f1 (SDF + features), f2 (RGB), beta
- :mod:`~mononerd.models.rendering`: own-view and other-view volume rendering
- :mod:`~mononerd.models.voxels`: frustum -> voxel features (tanh density gate)
- :mod:`~mononerd.models.losses`: SSIM, RGB, depth and SDF losses
- :mod:`~mononerd.models.representation`: the above assembled
- :mod:`~mononerd.models.bev`, :mod:`~mononerd.models.head`: BEV backbone, anchor head
  (anchors, targets, box coder, losses, NMS)
- :mod:`~mononerd.models.detection_losses`: the head's element-wise losses (focal,
  smooth-L1, sin difference, direction bins)
- :mod:`~mononerd.models.imitation`: optional feature imitation of a LiDAR teacher
- :mod:`~mononerd.models.aux2d`: optional 2D auxiliary (ATSS) head on the neck's context
- :mod:`~mononerd.models.layers`: shared conv + norm blocks, the initialisation, the DDP
  reductions
- :mod:`~mononerd.models.mononerd`: :class:`MonoNeRD`, the whole detector (eval: boxes,
  scores, labels; :func:`mononerd.data.kitti_lines` writes them as KITTI lines)
- :mod:`~mononerd.models.teacher`: :class:`LidarTeacher`, the built-in LiDAR teacher
"""

from mononerd.models.mononerd import MonoNeRD, count_parameters
from mononerd.models.representation import Representation
from mononerd.models.teacher import LidarTeacher

__all__ = ["LidarTeacher", "MonoNeRD", "Representation", "count_parameters"]
