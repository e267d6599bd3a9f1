# MSSG on the embedded default, arranged for accuracy per CPU-second (issue 14), the main job's config:
# - model.fusion.late: the WSA context blocks run on the point BEV before the text product, so with grouped batches
#   (train.group_by_keyframe) a step grounds every command of a keyframe for about the cost of one;
# - model.aux_detection: the detector's 10-class head on the same BEV, trained on every annotated object of the
#   keyframe (recognition, the main source of wrong boxes), 4 % more CPU per step.
# Measured at 928 steps on a 2,000-command dev dataroot of another seed (BEV AP@A): late fusion alone 26.4 on the
# default 2,000 train commands; with the aux head and 4x the scenes (the quick start simulates --train 8000) 31.4,
# +3.9 ± 1.0 over the same without the aux head. mssg_sim.yaml is the paper's order (no aux head).
# - model.fusion.word_attention + model.loss.target_sigma: each cell reads the command's tokens, and the GT cell's
#   neighbours are not negatives; at the main job's 2,067 steps on its data, held out (seed 11) +8.1 ± 1.2 BEV AP@A
#   (36.6 -> 44.7) for 1.12x the CPU per step. Both 0 = the paper's fusion and target.
_base_: mssg_sim.yaml
data:
  all_boxes: true       # every annotated object of the keyframe, for model.aux_detection
model:
  fusion:
    late: true
    word_attention: 32  # key width of the cells' attention over the command's tokens (0: off, the paper)
  aux_detection:
    weight: 1.0
  loss:
    target_sigma: 1.0   # Gaussian confidence target, in cells (0: the paper's one-hot GT cell)
  # a text-conditioned prior over the grid (models/spatial_prior.py): "on the left", "far" as a logit bonus that the
  # command's tokens mix from learned functions of each cell's position; at the main job's 3,396 steps of 1 keyframe on
  # its data, held out (seed 11) 46.0 -> 52.2 BEV AP@A, +6.2 ± 1.1 paired (side commands +23.9, ordinal +13.8), dev
  # +6.5 ± 1.0, for 1.6 % more CPU per step; null = the paper's heatmap
  spatial_prior:
    basis: 16
    hidden: 32
train:
  group_by_keyframe: true
  # keyframes per step, each with all its commands (~9 on the main job's data): 1 keyframe, twice the steps of 2 for
  # 1.09x the CPU, dev +2.1 ± 1.0 BEV AP@A over 3 training seeds; at the main job's budget held out +0.6 over 2
  # (docs/EXPERIMENTS.md, "Training seeds"); per process: the quick start's two torchrun processes make 2
  # keyframes per step
  batch_size: 1
  # the pretrained embeddings and first BERT layer stay as pretrained, the top layer fine-tunes at lr/10: no gradient
  # below it, 1.16x the steps per CPU-second; at equal steps dev +0.6 ± 1.0 (1,000), held out -1.8 ± 1.0 (1,125)
  freeze: [text_encoder.bert.embeddings, text_encoder.bert.encoder.layer.0]
