# MonoNeRD on Waymo converted to the KITTI layout: front camera, 640 x 960 input,
# 16 + 4 epochs, grid y in [-25.6, 25.6].
base: kitti
name: waymo
data:
  root: data/waymo
  scale: 0.5
  crop_height: 640
  max_width: 960
model:
  voxel:
    y: [-25.6, 25.6]
train:
  epochs: 20
  decay_epochs: [16]
