# GBD (MSSG paper Sec. 3.2): frozen detector proposals, 5-point BEV RoI features, a text encoder
# (gbd_gru.yaml / gbd_bert.yaml), cosine matching in a 512-d space. model.detector comes from
# centerpoint_{sim,talk2car}.yaml through a {file, key: model, into: model.detector} _base_ entry.
model:
  type: gbd
  matching:
    latent_dim: 512
    hidden_dim: 512
    temperature: 10.0
    learn_temperature: true
