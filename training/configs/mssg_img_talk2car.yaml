# MSSG + Img on real Talk2Car / nuScenes, the paper's settings (Sec. 3.4, 4): ImageNet-pretrained ResNet-152
# on the full-resolution CAM_FRONT image. The weights are a local folder (no downloads at run time):
#   python -m training.train --config mssg_img_talk2car.yaml --dataroot /data/nuscenes \
#       --set model.image_encoder.pretrained=/models/resnet-152 --out runs/mssg_img_t2c
# (any transformers ResNetModel / ResNetForImageClassification folder, e.g. microsoft/resnet-152 saved offline).
# Everything else is mssg_talk2car.yaml (VoxelNet 0.075 m, 180 x 180 BEV, the paper's schedule).
# Raw pixels and attribute grounding as in mssg_img_sim.yaml (measured on the embedded data only; real
# Talk2Car commands name colours as the simulator's do, and the labels come from the commands alone).
_base_: mssg_talk2car.yaml
name: mssg_img_talk2car
data:
  load_image: true
model:
  image_encoder:
    type: resnet
    depth: 152
    width: 1.0
    num_stages: 4       # feature stride 32
    input_scale: 1.0
    out_channels: 128
    frozen: false
    pretrained: null    # required in practice: set it to the local ResNet-152 folder
  image_lifting:
    heights: [-1.6, -1.0, -0.4, 0.2, 0.8]
    reduce: mean
    rgb: true
    out_channels: 128
  fusion:
    bev_merge: concat
  attributes:
    words: [white, black, silver, "grey|gray", red, blue, green, yellow, orange, brown]
