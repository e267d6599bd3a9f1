# mssg_late_sim with painted points: each LiDAR point carries CAM_FRONT's r, g, b at its pixel
# (data.paint_points, models.inputs.paint_points) and attribute grounding reads the colour a command names from
# them (models.attributes.PaintedColourBEV) instead of from an image branch: no image in the batch.
_base_: mssg_late_sim.yaml
data:
  paint_points: true
model:
  attributes:           # weak labels: each command's first colour word (no annotation needed)
    words: [white, black, silver, "grey|gray", red, blue, green, yellow, orange, brown]
    painted_columns: [5, 6, 7]   # r, g, b after x, y, z, intensity, ring
    painted_pool: 3              # each cell also sees its 8 neighbours' colours (a car's sides around its centre)
