# detector_sim with the light camera branch of mssg_late_img_sim (_base_/models/resnet18_light.yaml): the detector
# that MSSG+Pre+Img of the comparison (scripts/reproduce_comparison.sh) starts from, every tensor of its point and
# image branches matching (detector_img_sim's wider ResNet does not fit that model's branch).
_base_: [detector_sim.yaml, _base_/models/resnet18_light.yaml]
name: detector_img_light_sim
data:
  load_image: true
