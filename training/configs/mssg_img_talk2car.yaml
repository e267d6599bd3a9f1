# MSSG + Img on real Talk2Car / nuScenes, the paper's settings (Sec. 3.4, 4): ImageNet-pretrained ResNet-152
# on the full-resolution CAM_FRONT image. The weights are a local folder (no downloads at run time):
#   python -m training.train --config mssg_img_talk2car.yaml --dataroot /data/nuscenes \
#       --set model.image_encoder.pretrained=/models/resnet-152 --out runs/mssg_img_t2c
# (any transformers ResNetModel / ResNetForImageClassification folder, e.g. microsoft/resnet-152 saved offline).
# Everything else is mssg_talk2car.yaml (VoxelNet 0.075 m, 180 x 180 BEV, the paper's schedule).
# Raw pixels and attribute grounding as in mssg_img_sim.yaml (measured on the embedded data only; real
# Talk2Car commands name colours as the simulator's do, and the labels come from the commands alone).
_base_: [mssg_talk2car.yaml, _base_/models/resnet152.yaml, _base_/models/mssg_img.yaml]
name: mssg_img_talk2car
data:
  load_image: true
