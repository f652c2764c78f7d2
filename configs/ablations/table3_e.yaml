# Table 3 (e): with the 3D conv blocks, L_rgb, L_depth.
base: ../kitti.yaml
name: table3_e
model:
  loss: {rgb: 1.0, depth: 1.0, sdf: 0.0}
