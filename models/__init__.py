"""Torch modules, box geometry, the models' input contract and checkpoint loading: all the grounder's
runtime needs (no ROS, no training code, no nuScenes devkit)."""
