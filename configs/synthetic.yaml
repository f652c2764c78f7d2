# A CPU-sized MonoNeRD for the embedded synthetic dataset (`mononerd demo`): the
# frames are generated at KITTI size and read at 1/4 scale (96 x 320 input), with a
# narrow backbone, 24 planes, 0.5 m voxels over 40 x 40 m and Car only, so that the
# whole detector trains in minutes on 2 CPU cores. The layers are those of the KITTI
# model; only widths, depths and sizes change.
base: kitti
name: synthetic
data:
  root: data/synthetic
  classes: [Car]
  scale: 0.25
  crop_height: null
  max_width: null
  cache: true               # 160 small training frames: decoded once
  synthetic:
    frames: 200
    seed: 0
    size: [375, 1242]
    objects: [4, 12]
    pedestrians: false
    val_fraction: 0.2
model:
  channels: 16
  backbone:
    stem: 16
    widths: [16, 32, 32, 32]
    blocks: [1, 1, 1, 1]
    spp_channels: 8
    spp_pools: [[16, 16], [8, 8], [4, 4], [2, 2]]
    upconv: [16, 16]
  frustum:
    num_planes: 24
    near: 2.0
    far: 42.0
  voxel:
    x: [2.0, 42.0]
    y: [-20.0, 20.0]
    z: [-3.0, 1.0]
    voxel_size: 0.5
  render:
    background_depth: last_boundary   # as the demo was measured (the authors': far, the default)
  bev:
    channels: 32
  head:
    anchors:
      - {class_name: Car, size: [3.9, 1.6, 1.56], rotations: [0.0, 1.57], bottom_height: -1.78,
         matched_threshold: 0.6, unmatched_threshold: 0.45}
train:
  epochs: 30
  decay_epochs: [24]
  batch_size: 2
  seed: 0
