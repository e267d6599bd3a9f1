# The main job's config (issue 14): mssg_late_sim (late fusion, grouped keyframes, aux detection head, word
# attention, Gaussian target) + a light camera branch for the commands that name a colour (~30 % of the
# simulator's; LiDAR intensity never carries colour): the lifted CAM_FRONT pixels and attribute grounding
# (mssg_img.yaml, README "Colour and the camera branch") beside a one-stage, quarter-width ResNet-18 at 320 x 180.
# The pixels carry the colour from the first step; a bigger ResNet from random weights adds little in the main
# job's steps and costs most of the branch's time. At about equal CPU on the main job's data (seed-21 dev
# dataroot, 2 training seeds each, 1 thread): 44.8 BEV AP@A at 2,000 steps (~630 CPU s) against mssg_late_sim's
# 41.5 at 2,818 (~620 CPU s), colour commands 39.2 against 31.7 (README, "A light camera branch").
# The exported backends (training.export) do not take the image branch yet: use mssg_late_sim.yaml for them.
_base_: [mssg_late_sim.yaml, _base_/models/resnet18_thin.yaml, _base_/models/mssg_img.yaml]
data:
  load_image: true
model:
  image_encoder:
    num_stages: 1       # stride 4: an 80 x 45 feature map
    width: 0.25
    input_scale: 0.2    # 1600 x 900 -> 320 x 180 (the lifted pixels are sampled from this image too)
    out_channels: 16
