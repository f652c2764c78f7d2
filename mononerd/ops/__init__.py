"""mononerd.ops: fused, differentiable operators of MonoNeRD.

Each op has a pure-PyTorch reference (the readable definition), a C++ CPU
kernel and a Triton GPU kernel behind one public function with a ``backend``
argument ("auto", "torch", "cpp", "triton").
"""

from mononerd.ops._buffers import release_buffers
from mononerd.ops._ext import backends
from mononerd.ops.boxes import iou_3d, iou_bev, nms_bev
from mononerd.ops.frustum_sampling import VoxelGrid, frustum_to_voxel, sample_frustum
from mononerd.ops.volume_render import RenderOutput, sdf_to_density, volume_render

__all__ = [
    "RenderOutput",
    "VoxelGrid",
    "backends",
    "frustum_to_voxel",
    "iou_3d",
    "iou_bev",
    "nms_bev",
    "release_buffers",
    "sample_frustum",
    "sdf_to_density",
    "volume_render",
]
