# MSSG + Img (Sec. 3.4) on the embedded dataroot: the CAM_FRONT image through a thin ResNet-18, lifted into
# the point BEV grid (pseudo-cube) and concatenated with the point BEV map before the language fusion.
# Colour lives only in the image (~30 % of the simulator's commands carry the `color` tag). The paper's branch
# alone gains ~2 BEV AP@A on colour commands here; with the raw pixels lifted too and attribute grounding
# (models/attributes.py: the colour word against each cell's colour, added to the heatmap) it gains 10.7 on
# the 708 colour commands of the held-out seed-1 dataroot (docs/EXPERIMENTS.md, "Colour and the camera branch").
_base_: [mssg_sim.yaml, _base_/models/resnet18_thin.yaml, _base_/models/mssg_img.yaml]
name: mssg_img_sim
data:
  load_image: true
