# MonoNeRD on KITTI (the paper's setting; the authors' mononerd.3d-and-bev config
# with the optional LiDAR-teacher imitation and 2D auxiliary head switched off; their
# config trains with both: loss.aux_2d: 1.0 switches the 2D head on, model.aux_2d holds
# its settings). configs/kitti_paper.yaml is the authors' recipe with both on.
name: kitti
data:
  root: data/kitti
  classes: [Car, Pedestrian, Cyclist]
  train_split: train
  val_split: val
  crop_height: 320          # bottom 320 rows, padded to 320 x 1248
  max_width: 1280
  pad_multiple: 32
  max_truncation: 0.98
model:
  channels: 32
  ops_backend: auto
  backbone:
    stem: 64
    widths: [64, 128, 128, 128]
    blocks: [3, 4, 6, 3]      # ResNet-34
    strides: [1, 2, 1, 1]
    dilations: [1, 1, 2, 4]
    spp_channels: 32
    spp_pools: [[64, 64], [32, 32], [16, 16], [8, 8]]
    upconv: [64, 32]
    out_channels: 32
    pretrained: null          # torchvision (the authors': ImageNet resnet34) or a state-dict path
  frustum:
    num_planes: 72
    near: 2.0
    far: 59.6
    lifting: qkv
    jitter: true
  fields:
    enabled: true
    hidden_convs: 2
    softplus_beta: 100.0
    beta_init: 0.01
    beta_min: 0.0001
  render:
    other_view: false
    background_rgb: 1.0
  voxel:
    x: [2.0, 59.6]
    y: [-30.4, 30.4]
    z: [-3.0, 1.0]
    voxel_size: 0.2
    density_gate: true
    convs: 1
    pool_z: 4
  bev:
    channels: 64
    gn: true
  head:
    num_convs: 2
    anchors:
      - {class_name: Car, size: [3.9, 1.6, 1.56], rotations: [0.0, 1.57], bottom_height: -1.78,
         matched_threshold: 0.6, unmatched_threshold: 0.45}
      - {class_name: Pedestrian, size: [0.8, 0.6, 1.73], rotations: [0.0, 1.57], bottom_height: -0.6,
         matched_threshold: 0.5, unmatched_threshold: 0.35}
      - {class_name: Cyclist, size: [1.76, 0.6, 1.73], rotations: [0.0, 1.57], bottom_height: -0.6,
         matched_threshold: 0.5, unmatched_threshold: 0.35}
    dir_offset: 0.78539
    dir_limit_offset: 0.0
    num_dir_bins: 2
    score_threshold: 0.1
    nms_threshold: 0.25
    nms_pre: 4096
    nms_post: 500
  loss:
    rgb: 1.0
    depth: 1.0
    sdf: 1.0
    right_rgb: 0.0
    cls: 1.0
    loc: 0.5
    dir: 0.2
    iou: 1.0
    code_weights: [1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0]
    imitation: 0.0            # > 0 needs a teacher: --teacher-ckpt (the authors: 1.0, kitti_paper)
    aux_2d: 0.0               # > 0 switches the 2D auxiliary head on (the authors: 1.0)
  aux_2d:                     # the authors' ATSSAdvHead settings
    branch: [128, 32]
    fpn_channels: 64
    num_levels: 5             # strides 4, 8, 16, 32, 64
    stacked_convs: 4
    feat_channels: 64
    anchor_scale: 16.0
    target_stds: [0.1, 0.1, 0.2, 0.2]
    topk: 9
    use_3d_center: true
    cls_weight: 1.0
    bbox_weight: 2.0
    centerness_weight: 1.0
    score_threshold: 0.05
    nms_threshold: 0.6
    nms_pre: 1000
    max_per_image: 100
train:
  epochs: 60
  batch_size: 1              # per GPU; the paper trains on 4 GPUs
  lr: 0.001
  weight_decay: 0.0001
  betas: [0.9, 0.999]
  warmup_epochs: 1.0         # cosine warm-up from lr / 10
  warmup_div: 10.0
  decay_epochs: [50]
  lr_decay: 0.1
  grad_clip: null            # configured at 10 by the authors but never applied
  sync_bn: true              # under DDP: BatchNorm statistics over all processes (--sync_bn)
  seed: 666
