# mssg_late_sim (late fusion, grouped keyframes, aux detection head, word attention, Gaussian target) + a light
# camera branch for the commands that name a colour (~30 % of the simulator's; LiDAR intensity never carries
# colour): the lifted CAM_FRONT pixels and attribute grounding (mssg_img.yaml, README "Colour and the camera
# branch") beside the light ResNet-18 of _base_/models/resnet18_light.yaml.
# Tried as the main job (docs/EXPERIMENTS.md, "Where the wrong boxes land"): the budget buys 1,757 steps
# instead of 2,818, and on the seed-11 held-out dataroot over 3 training seeds it is -0.5 ± 0.8 BEV AP@A against
# mssg_late_sim (colour commands +9.7 ± 1.7, relations -6.8 ± 1.5, @B -3.6 ± 0.7), so the main job stays LiDAR only.
# The exported backends (training.export) do not take the image branch yet.
_base_: [mssg_late_sim.yaml, _base_/models/resnet18_light.yaml, _base_/models/mssg_img.yaml]
data:
  load_image: true
