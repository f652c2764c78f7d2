# Table 3 (d): with the 3D conv blocks, L_depth.
base: ../kitti.yaml
name: table3_d
model:
  loss: {rgb: 0.0, depth: 1.0, sdf: 0.0}
