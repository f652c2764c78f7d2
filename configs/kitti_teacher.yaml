# The built-in LiDAR teacher for feature imitation (mononerd.models.LidarTeacher):
# LIGA-Stereo's LiDAR detector (SECONDNet, VoxelBackBone4xNoFinalBnReLU, HgBEVBackbone,
# DetHead) with dense 3D convs on the KITTI student's grid, so that its "volume" and
# "bev" features have the student's shapes. Train it first:
#   mononerd train kitti_teacher
# then the student with imitation:
#   mononerd train kitti --teacher-ckpt runs/kitti_teacher/last.pt  (with model.loss.imitation > 0)
# As LIGA's teacher: no GroupNorm (BatchNorm) in the BEV backbone and the head, input x, y, z.
# LIGA trains it with adam_onecycle (lr 0.003, weight decay 0.01, 80 epochs, batch 4 per
# GPU, gradient clip 10); this trainer has no one-cycle schedule: a one-epoch warm-up to
# lr 0.003, then x0.1 at epoch 70.
base: kitti
name: kitti_teacher
model:
  kind: lidar_teacher
  bev:
    gn: false
  head:
    gn: false
  lidar_teacher:
    point_features: 3
    widths: [16, 16, 32, 64, 64]
    blocks: [1, 1, 3, 3, 3]
    z_strides: [1, 1, 2, 2, 1]
    norm_eps: 0.001
    norm_momentum: 0.01
train:
  epochs: 80
  batch_size: 4
  lr: 0.003
  weight_decay: 0.01
  decay_epochs: [70]
  grad_clip: 10.0
