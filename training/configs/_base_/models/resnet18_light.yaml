# The light camera branch (mssg_late_img_sim, docs/EXPERIMENTS.md, "Where the wrong boxes land"): a one-stage,
# quarter-width ResNet-18 at 320 x 180 beside the lifted pixels themselves, which carry the colour from the first
# step (a bigger ResNet from random weights costs most of the branch's time). detector_img_light_sim uses the same
# branch, so that MSSG+Pre+Img can start every image tensor from it.
_base_: resnet18_thin.yaml
model:
  image_encoder:
    num_stages: 1       # stride 4: an 80 x 45 feature map
    width: 0.25
    input_scale: 0.2    # 1600 x 900 -> 320 x 180 (the lifted pixels are sampled from this image too)
    out_channels: 16
  image_lifting:
    rgb: true           # the resized pixels too, per height
