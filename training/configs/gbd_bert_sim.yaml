# GBD-BERT (MSSG paper Sec. 3.2) on the embedded dataroot: frozen detector_sim proposals (K = 128),
# 5-point BEV RoI features, the first 2 BERT layers ([CLS]) as text encoder, cosine matching in a 512-d space.
#   python -m training.train --config training/configs/gbd_bert_sim.yaml --init-from runs/det_sim/model --out runs/gbd_bert_sim
# model.detector is detector_sim.yaml's architecture (_base_/models/centerpoint_sim.yaml, nested by the first entry).
_base_:
  - {file: _base_/models/centerpoint_sim.yaml, key: model, into: model.detector}
  - _base_/models/gbd_bert.yaml
  - _base_/data/sim.yaml
  - _base_/schedules/sgd_step_20e.yaml
name: gbd_bert_sim
# the embedded default trains MSSG 4 epochs, so GBD gets 4 too, with the lr drop at the same fraction (0.8)
train:
  epochs: 4
