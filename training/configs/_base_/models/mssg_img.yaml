# MSSG + Img's fusion on top of an image branch (resnet18_thin.yaml / resnet152.yaml): the lifted map is
# concatenated with the point BEV map before the language fusion, the resized raw pixels are lifted too, and
# attribute grounding (models/attributes.py) adds the colour word against each cell's colour to the heatmap.
model:
  image_lifting:
    rgb: true           # the resized pixels too, per height: colour from the first step, before the ResNet learns it
  fusion:
    bev_merge: concat   # G([P; I]); add | multiply need equal widths (the image map then takes the point map's)
  attributes:           # weak labels: each command's first colour word (no annotation needed)
    words: [white, black, silver, "grey|gray", red, blue, green, yellow, orange, brown]
