# Table 3 (f): with the 3D conv blocks, L_depth, L_sdf.
base: ../kitti.yaml
name: table3_f
model:
  loss: {rgb: 0.0, depth: 1.0, sdf: 1.0}
