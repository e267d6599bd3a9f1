# MSSG + Pre + Img on the embedded dataroot: the image branch of mssg_img_sim.yaml, with the point encoder and
# BEV backbone initialised from a detector trained on the same data (the paper's best row):
#   python -m training.train --config mssg_pre_img_sim.yaml --init-from runs/det_img_sim/model --out runs/mssg_pre_img_sim
# With detector_img_sim as DET, the image branch is pre-trained too (all but its first conv, which here also
# takes the raw pixels). With mssg_img_sim's attribute grounding, on the held-out seed-1 dataroot (2,000
# commands): 35.2 BEV AP@A and 39.3 on the 708 colour commands, +7.6 and +14.1 over MSSG (docs/EXPERIMENTS.md).
# --init-from copies every tensor whose name and shape match.
_base_: [mssg_pre_sim.yaml, mssg_img_sim.yaml]
name: mssg_pre_img_sim
