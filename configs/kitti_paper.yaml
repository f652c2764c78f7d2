# The authors' released KITTI recipe (mononerd.3d-and-bev.yaml in cskkxjk/MonoNeRD): the
# kitti config with the LiDAR-teacher feature imitation (weight 1.0 on each of the BEV and
# volume layers) and the 2D auxiliary head (weight 1.0; inside it focal 1.0, GIoU 2.0,
# centerness 1.0, as model.aux_2d in kitti.yaml) switched on, and the backbone's stem,
# layer1 and layer2 from torchvision's ImageNet resnet34 (needs torchvision and internet
# once). The other loss weights are kitti.yaml's, the authors' (rgb, depth, sdf 1.0; right
# view 0; cls 1.0, loc 0.5, dir 0.2, iou 1.0). Train the teacher first:
#   mononerd train kitti_teacher --data data/kitti --out runs/kitti_teacher
#   torchrun --nproc_per_node 4 -m mononerd train kitti_paper --data data/kitti \
#       --teacher-ckpt runs/kitti_teacher/last.pt --out runs/kitti_paper
base: kitti
name: kitti_paper
model:
  backbone:
    pretrained: torchvision
  loss:
    imitation: 1.0
    aux_2d: 1.0
