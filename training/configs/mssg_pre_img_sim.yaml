# MSSG + Img with the point encoder + BEV backbone initialised from a detector trained on the embedded data:
#   python -m training.train --config mssg_pre_img_sim.yaml --init-from DET/model --out runs/mssg_pre_img_sim
# --init-from copies every tensor whose name and shape match. This is mssg_img_sim.yaml for now: switch
# `_base_` to [mssg_pre_sim.yaml, mssg_img_sim.yaml] once mssg_pre_sim.yaml (the GBD/detector issue) lands.
_base_: mssg_img_sim.yaml
name: mssg_pre_img_sim
