# mssg_late_sim with painted points: each LiDAR point carries CAM_FRONT's r, g, b at its pixel
# (data.paint_points, models.inputs.paint_points) and attribute grounding reads the colour a command names from
# them (models.attributes.PaintedColourBEV) instead of from an image branch: no image in the batch.
_base_: mssg_late_sim.yaml
data:
  paint_points: true
  # half the train commands worded again by the paraphrase grammar (colour after a vehicle's noun, its own names and
  # templates; training.sim.reword.reword_share): at the main job's 3,396 steps of 1 keyframe on its data, 2 seeds,
  # dev words (the held-out grammar) +5.3 ± 0.9 BEV AP@A paired (colour +13.1), dev -0.9 ± 0.8; held out (seed 11)
  # words +4.3 ± 1.0, -1.4 ± 0.8 in the training words; null = the training grammar only
  train_rewording: {grammar: paraphrase, share: 0.5, seed: 0}
model:
  attributes:           # weak labels from the command's words (no annotation needed)
    words: [white, black, silver, "grey|gray", red, blue, green, yellow, orange, brown]
    # the first colour word unless a relation word comes before it ("behind the red bus" names the anchor's colour):
    # at the main job's 3,396 steps of 1 keyframe on its data, held out (seed 11) 52.2 -> 55.0 BEV AP@A, +2.7 ± 0.9
    # paired (colour +7.9, relation +6.0), dev +2.0 ± 1.0, held-out words -2.0 ± 1.0; "first": every first colour word
    label_rule: before_relation
    painted_columns: [5, 6, 7]   # r, g, b after x, y, z, intensity, ring
    painted_pool: 3              # each cell also sees its 8 neighbours' colours (a car's sides around its centre)
