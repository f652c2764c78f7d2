# Table 3 (c): with the 3D conv blocks, L_rgb.
base: ../kitti.yaml
name: table3_c
model:
  loss: {rgb: 1.0, depth: 0.0, sdf: 0.0}
