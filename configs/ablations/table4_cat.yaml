# Table 4, row 2: positional features concatenated with the back-projected image
# features ("Cat.") instead of the QKV lifting; otherwise Table 3 (g).
base: ../kitti.yaml
name: table4_cat
model:
  frustum: {lifting: cat}
