# The paper's image branch: ImageNet-pretrained ResNet-152 on the full-resolution CAM_FRONT image. The weights
# are a local folder (no downloads at run time): --set model.image_encoder.pretrained=/models/resnet-152
# (any transformers ResNetModel / ResNetForImageClassification folder, e.g. microsoft/resnet-152 saved offline).
_base_: image_lifting.yaml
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
    out_channels: 128
