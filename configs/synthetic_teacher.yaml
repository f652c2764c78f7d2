# The built-in LiDAR teacher (mononerd.models.LidarTeacher) for the synthetic student
# (configs/synthetic.yaml): the same grid (0.5 m voxels, 40 x 40 x 4 m), channels and BEV
# width, so that its features fit the student's imitation. Narrower and shallower 3D
# stages than the KITTI teacher and BatchNorm momentum 0.1 (PyTorch's default) so that
# its running statistics settle within a short CPU run.
#   mononerd train synthetic_teacher
#   mononerd train synthetic --teacher-ckpt runs/synthetic_teacher/last.pt  (with model.loss.imitation > 0)
base: synthetic
name: synthetic_teacher
model:
  kind: lidar_teacher
  bev:
    gn: false
  head:
    gn: false
  lidar_teacher:
    point_features: 3
    widths: [8, 8, 16, 32, 32]
    blocks: [1, 1, 2, 2, 2]
    z_strides: [1, 1, 2, 2, 1]
    norm_momentum: 0.1
train:
  lr: 0.003
  grad_clip: 10.0
