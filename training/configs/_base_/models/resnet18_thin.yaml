# The embedded dataroot's image branch: a thinned ResNet-18 on the downscaled CAM_FRONT image, lifted into
# 32 channels. Shared by mssg_img_sim.yaml and detector_img_sim.yaml (so the detector pre-trains it).
_base_: image_lifting.yaml
model:
  image_encoder:
    type: resnet
    depth: 18
    width: 0.5          # thinned for 2 CPU cores; 1.0 to load ImageNet weights
    num_stages: 2       # feature stride 8: a 60 x 34 map, ~27 original pixels per feature
    input_scale: 0.3    # 1600x900 -> 480x270 before the encoder (~110 ms on 2 threads; 640x360 at 3 stages: ~1 s)
    out_channels: 32
    frozen: false
    pretrained: null    # a local transformers ResNetModel folder (needs width 1.0); null = random init (warned)
  image_lifting:
    out_channels: 32
