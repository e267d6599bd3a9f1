# MSSG + Img (Sec. 3.4) on the embedded dataroot: the CAM_FRONT image through a thin ResNet-18, lifted into
# the point BEV grid (pseudo-cube) and concatenated with the point BEV map before the language fusion.
# Colour lives only in the image (~30 % of the simulator's commands carry the `color` tag). The paper's branch
# alone gains ~2 BEV AP@A on colour commands here; with the raw pixels lifted too and attribute grounding
# (models/attributes.py: the colour word against each cell's colour, added to the heatmap) it gains 10.7 on
# the 708 colour commands of the held-out seed-1 dataroot (README, "Colour and the camera branch").
_base_: mssg_sim.yaml
name: mssg_img_sim
data:
  load_image: true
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
    heights: [-1.6, -1.0, -0.4, 0.2, 0.8]   # LiDAR frame, m: ~0.2-2.6 m above the road
    reduce: mean
    rgb: true           # the resized pixels too, per height: colour from the first step, before the ResNet learns it
    out_channels: 32
  fusion:
    bev_merge: concat   # G([P; I]); add | multiply need equal widths (the image map then takes the point map's)
  attributes:           # weak labels: each command's first colour word (no annotation needed)
    words: [white, black, silver, "grey|gray", red, blue, green, yellow, orange, brown]
