# Detector training: every annotated object of each keyframe is a target, one pass per keyframe.
data:
  all_boxes: true
  unique_keyframes: true   # one pass per annotated keyframe, not per command
