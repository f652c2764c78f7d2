# Table 3 (g): with the 3D conv blocks, L_rgb, L_depth, L_sdf (the full model, = kitti).
base: ../kitti.yaml
name: table3_g
model:
  loss: {rgb: 1.0, depth: 1.0, sdf: 1.0}
