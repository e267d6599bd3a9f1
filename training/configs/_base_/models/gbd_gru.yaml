# GBD-GRU ("Talk2Car*"): a Bi-GRU 512 text encoder.
_base_: gbd.yaml
model:
  text_encoder:
    type: gru
    embed_dim: 300
    hidden_size: 512    # final forward + backward states: 1024
    max_length: 64
