# Table 3 (a): no 3D conv blocks; voxel features sampled from F_P directly; no rendering losses.
base: ../kitti.yaml
name: table3_a
model:
  fields: {enabled: false}
  loss: {rgb: 0.0, depth: 0.0, sdf: 0.0}
