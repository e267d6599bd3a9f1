"""Build the train/val datasets a config describes (the `data` section).

The nuScenes tables are loaded once and shared by both splits: on v1.0-trainval that load is the slow part.

    data:
      dataroot: data/sim            # or --dataroot
      version: null                 # default: the single v1.0-* folder
      train_commands: null          # default: DATAROOT/talk2car/train_commands.json
      val_commands: null            # default: DATAROOT/talk2car/val_commands.json
      front_camera_filter: true     # keep points that project into CAM_FRONT (the paper's setting)
      load_image: false
      n_sweeps: 0
      augment: {scale_range: [0.95, 1.05], translate_std: [0.5, 0.5, 0.2]}   # train only; null disables
      all_boxes: false              # detector: every annotated object of the keyframe (sample.all_boxes)
      unique_keyframes: false       # detector: one command per keyframe (train split only)
"""
from __future__ import annotations

from pathlib import Path

from training.dataset import GlobalScaleTranslate, Talk2CarDataset, find_version, load_nuscenes


def commands_path(data_cfg: dict, dataroot: Path, split: str) -> Path:
    given = data_cfg.get(f"{split}_commands")
    path = Path(given) if given else dataroot / "talk2car" / f"{split}_commands.json"
    if not path.is_file():
        raise FileNotFoundError(f"{split} command file {path} does not exist "
                                f"(set data.{split}_commands or pass a dataroot that has talk2car/{split}_commands.json)")
    return path


def resolve_dataroot(config: dict, dataroot: str | Path | None = None, version: str | None = None) -> tuple[Path, str]:
    data_cfg = config.setdefault("data", {})
    root = dataroot or data_cfg.get("dataroot")
    if not root:
        raise ValueError("no dataroot: pass --dataroot or set data.dataroot")
    root = Path(root)
    if not root.is_dir():
        raise FileNotFoundError(f"dataroot {root} does not exist (generate the embedded one with "
                                f"`python -m training.sim --out {root}`)")
    version = version or data_cfg.get("version") or find_version(root)
    data_cfg["dataroot"], data_cfg["version"] = str(root), version
    return root, version


def build_dataset(config: dict, split: str, nusc=None, commands: str | Path | None = None, augment: bool = False,
                  dataroot: str | Path | None = None, version: str | None = None) -> Talk2CarDataset:
    root, version = resolve_dataroot(config, dataroot, version)
    data_cfg = config["data"]
    nusc = nusc or load_nuscenes(root, version)
    aug_cfg = data_cfg.get("augment") if augment else None
    return Talk2CarDataset(
        root, Path(commands) if commands else commands_path(data_cfg, root, split), version=version, nusc=nusc,
        front_camera_filter=bool(data_cfg.get("front_camera_filter", True)),
        load_image=bool(data_cfg.get("load_image", False)), n_sweeps=int(data_cfg.get("n_sweeps", 0)),
        augment=GlobalScaleTranslate(**aug_cfg) if aug_cfg else None,
        seed=int(config.get("train", {}).get("seed", 0)) if aug_cfg else None,
        with_all_boxes=bool(data_cfg.get("all_boxes", False)),
        unique_keyframes=bool(data_cfg.get("unique_keyframes", False)) and split == "train")


def build_datasets(config: dict, dataroot=None, version=None) -> tuple[Talk2CarDataset, Talk2CarDataset]:
    root, version = resolve_dataroot(config, dataroot, version)
    nusc = load_nuscenes(root, version)
    return (build_dataset(config, "train", nusc, augment=True),
            build_dataset(config, "val", nusc, augment=False))
