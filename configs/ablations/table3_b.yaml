# Table 3 (b): with the 3D conv blocks, no rendering loss.
base: ../kitti.yaml
name: table3_b
model:
  loss: {rgb: 0.0, depth: 0.0, sdf: 0.0}
