"""The data wing: where samples come from.

- ``talk2car``: the Talk2Car v1.1 command files (parsing, validation, the super-class filter);
- ``nuscenes``: the nuScenes loader (``Talk2CarDataset``: camera-frame boxes to the LiDAR frame, points,
  images, calibration, every box of a keyframe);
- ``augment``: point-cloud augmentation that moves points and boxes together;
- ``annotations``: the LiDAR-frame ground-truth export the evaluator reads (``python -m training.annotations``);
- ``builder``: ``data.type`` -> a data source (registry ``DATASETS``, default ``talk2car_nuscenes``) and
  ``build_dataset`` / ``build_datasets`` for the CLIs.

Everything here yields :class:`models.inputs.GroundingSample`, the models' input contract.
"""
