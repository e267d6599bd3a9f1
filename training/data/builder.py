"""Build the datasets a config describes (the ``data`` section), by ``data.type``.

A dataset type is one entry in :data:`DATASETS`: a class built from the full config (plus the CLI's
``--dataroot`` / ``--version``) whose ``split(name, commands=None, augment=False)`` returns that split's
torch Dataset of :class:`models.inputs.GroundingSample`. A second dataset is one file plus one
``DATASETS.register`` line. The default, ``talk2car_nuscenes``, reads Talk2Car commands on a nuScenes
dataroot (real or simulated) and loads the nuScenes tables once for all its splits (on v1.0-trainval that
load is the slow part).

    data:
      type: talk2car_nuscenes       # the default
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
      paint_points: false           # append CAM_FRONT's r, g, b to each point (models.inputs.paint_points)
      dev_fraction: 0               # > 0: hold out this share of the train file's scenes as split "dev"
      train_rewording: null         # simulated dataroots: {grammar: paraphrase, share: 0.5, seed: 0} words that
                                    # share of the train commands again by a second training grammar (sim/meta.json);
                                    # a list of such mappings applies each in order; each_epoch: true in one
                                    # draws its words afresh every epoch (epoch 0 keeps the seed's own draw)

The dev split is how checkpoints are selected without touching val (the split the paper reports). With
``data.dev_fraction`` f > 0, ``split("dev")`` is the commands of the train command file on round(f x scenes)
of its scenes (at least one) and ``split("train")`` the rest: scene-disjoint, and deterministic (the scenes
with the smallest SHA-1 of their scene token, looked up in the nuScenes tables as cam sample_data -> sample
-> scene, so real and simulated dataroots split the same way, independent of ``train.seed``).
``python -m training.evaluate --split dev`` on a checkpoint rebuilds exactly that split from its config.
"""
from __future__ import annotations

import functools
import hashlib
import logging
from pathlib import Path
from typing import Optional

from models.registry import Registry, call_with_config
from training.data.augment import GlobalScaleTranslate
from training.data.nuscenes import Talk2CarDataset, command_sample_data, find_version, load_nuscenes
from training.data.talk2car import load_commands

log = logging.getLogger(__name__)
DATASETS = Registry("data", default="talk2car_nuscenes")


@DATASETS.register("talk2car_nuscenes")
class Talk2CarNuScenes:
    """Talk2Car command files on a nuScenes-format dataroot; the tables are loaded on first use, once."""

    KEYS = ("type", "dataroot", "version", "train_commands", "val_commands", "front_camera_filter", "load_image",
            "n_sweeps", "augment", "all_boxes", "unique_keyframes", "dev_fraction", "paint_points", "train_rewording")

    def __init__(self, config: dict, dataroot: str | Path | None = None, version: str | None = None):
        data_cfg = config.setdefault("data", {})
        unknown = sorted(set(data_cfg) - set(self.KEYS))
        if unknown:
            raise ValueError(f"data (talk2car_nuscenes): unknown keys {unknown}; known: {sorted(self.KEYS)}")
        root = dataroot or data_cfg.get("dataroot")
        if not root:
            raise ValueError("no dataroot: pass --dataroot or set data.dataroot")
        self.root = Path(root)
        if not self.root.is_dir():
            raise FileNotFoundError(f"dataroot {self.root} does not exist (generate the embedded one with "
                                    f"`python -m training.sim --out {self.root}`)")
        self.version = version or data_cfg.get("version") or find_version(self.root)
        data_cfg["dataroot"], data_cfg["version"] = str(self.root), self.version
        self.data_cfg = data_cfg
        self.seed = int(config.get("train", {}).get("seed", 0))
        self.dev_fraction = dev_fraction_of(data_cfg)
        self._nusc = None

    @property
    def nusc(self):
        if self._nusc is None:
            self._nusc = load_nuscenes(self.root, self.version)
        return self._nusc

    def commands_path(self, split: str) -> Path:
        given = self.data_cfg.get(f"{split}_commands")
        path = Path(given) if given else self.root / "talk2car" / f"{split}_commands.json"
        if not path.is_file():
            raise FileNotFoundError(f"{split} command file {path} does not exist (set data.{split}_commands or "
                                    f"pass a dataroot that has talk2car/{split}_commands.json)")
        return path

    def scene_of(self, command) -> str:
        """The nuScenes scene token of a command (CAM_FRONT sample_data -> sample -> scene)."""
        cam_sd, _ = command_sample_data(self.nusc, command)
        return self.nusc.get("sample", cam_sd["sample_token"])["scene_token"]

    def dev_partition(self, commands: list) -> tuple[list, list]:
        """(train, dev) commands of a train command list: dev = the commands on :func:`dev_scenes` of its scenes."""
        scenes = [self.scene_of(c) for c in commands]
        dev = dev_scenes(scenes, self.dev_fraction)
        return ([c for c, s in zip(commands, scenes) if s not in dev],
                [c for c, s in zip(commands, scenes) if s in dev])

    def rewording(self, commands: list):
        """``data.train_rewording`` on the train commands (``training.sim.reword.reword_share``) as ``epoch ->
        commands``: one mapping of grammar, share, seed, each_epoch, or a list of them applied in order (a later one
        may word a command again). A mapping with ``each_epoch: true`` draws its words afresh in every epoch; the
        others are drawn once."""
        from training.metrics import load_json
        from training.sim.reword import reword_share

        spec = self.data_cfg["train_rewording"]
        specs = spec if isinstance(spec, list) else [spec]
        for one in specs:
            if not isinstance(one, dict) or set(one) - {"grammar", "share", "seed", "each_epoch"} \
                    or not isinstance(one.get("each_epoch", False), bool):
                raise ValueError("data.train_rewording must be a mapping of grammar, share, seed and each_epoch "
                                 f"(a bool), or a list of them, got {spec!r}")
        sidecar = self.root / "sim" / "meta.json"
        if not sidecar.is_file():
            raise FileNotFoundError(f"{sidecar} is missing: data.train_rewording needs a simulated dataroot")
        programs = load_json(sidecar, "simulator sidecar")["commands"]
        @functools.lru_cache(maxsize=1)  # a fixed mapping's epochs are all 0: its words are drawn once
        def worded(epochs: tuple) -> list:
            out = commands
            for one, one_epoch in zip(specs, epochs):
                args = {k: v for k, v in one.items() if k != "each_epoch"}
                out = reword_share(out, programs, **args, epoch=one_epoch)
            return out

        return lambda epoch: worded(tuple(epoch if one.get("each_epoch") else 0 for one in specs))

    def split(self, name: str, commands: str | Path | None = None, augment: bool = False) -> Talk2CarDataset:
        """``train``, ``val``, ``test`` (DATAROOT/talk2car/NAME_commands.json or data.NAME_commands), or ``dev``
        (carved from the train commands, or from ``commands`` when given, by ``data.dev_fraction``)."""
        cfg = self.data_cfg
        aug_cfg = cfg.get("augment") if augment else None
        source = Path(commands) if commands else self.commands_path("train" if name == "dev" else name)
        if name == "dev" and not self.dev_fraction:
            raise ValueError("split 'dev' needs data.dev_fraction > 0 (the share of the train scenes held out for "
                             "checkpoint selection); this config has none")
        if name in ("train", "dev") and self.dev_fraction:
            kept, held = self.dev_partition(load_commands(source))
            source = held if name == "dev" else kept
            log.info("%s split: %d commands from %s (data.dev_fraction %g, scene-disjoint)", name, len(source),
                     Path(commands) if commands else self.commands_path("train"), self.dev_fraction)
        rewording = None
        if name == "train" and cfg.get("train_rewording") is not None:
            source = source if isinstance(source, list) else load_commands(source)
            rewording = self.rewording(source)
        return Talk2CarDataset(
            self.root, source, version=self.version,
            nusc=self.nusc, front_camera_filter=bool(cfg.get("front_camera_filter", True)),
            load_image=bool(cfg.get("load_image", False)), n_sweeps=int(cfg.get("n_sweeps", 0)),
            augment=call_with_config(GlobalScaleTranslate, "data.augment", **aug_cfg) if aug_cfg else None,
            seed=self.seed if aug_cfg else None, with_all_boxes=bool(cfg.get("all_boxes", False)),
            unique_keyframes=bool(cfg.get("unique_keyframes", False)) and name == "train",
            paint_points=bool(cfg.get("paint_points", False)), rewording=rewording)


def dev_fraction_of(data_cfg: dict) -> float:
    """``data.dev_fraction`` as a float in [0, 1) (0 or null: no dev split)."""
    value = data_cfg.get("dev_fraction") or 0.0
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not 0.0 <= float(value) < 1.0:
        raise ValueError(f"data.dev_fraction must be a number in [0, 1), got {value!r}")
    return float(value)


def dev_scenes(scenes, fraction: float) -> set[str]:
    """The dev scenes among ``scenes`` (tokens, repeats allowed): the round(fraction x n) of the n distinct ones
    (at least one when fraction > 0, never all) with the smallest SHA-1 of their token. Deterministic, and a
    scene's membership does not depend on the seed or on the order of the commands."""
    distinct = sorted(set(scenes))
    if not fraction:
        return set()
    if len(distinct) < 2:
        raise ValueError(f"data.dev_fraction {fraction:g}: the train commands lie on {len(distinct)} scene(s); a "
                         f"scene-disjoint dev split needs at least 2")
    n_dev = min(max(1, round(fraction * len(distinct))), len(distinct) - 1)
    ranked = sorted(distinct, key=lambda s: hashlib.sha1(s.encode("utf-8")).hexdigest())
    return set(ranked[:n_dev])


def build_source(config: dict, dataroot: str | Path | None = None, version: str | None = None):
    """The ``data.type`` entry of :data:`DATASETS` for a config (fills in ``data.dataroot`` / ``data.version``)."""
    data_cfg = config.setdefault("data", {})
    return DATASETS.get(DATASETS.type_of(data_cfg))(config, dataroot=dataroot, version=version)


def build_dataset(config: dict, split: str, commands: str | Path | None = None, augment: bool = False,
                  dataroot: str | Path | None = None, version: str | None = None, source=None):
    """One split; ``source`` (from :func:`build_source`) shares loaded tables between calls."""
    source = source or build_source(config, dataroot, version)
    return source.split(split, commands=commands, augment=augment)


def build_datasets(config: dict, dataroot=None, version: Optional[str] = None):
    """(train with augmentation, val without) from one data source (train without the dev scenes, if any)."""
    source = build_source(config, dataroot, version)
    return source.split("train", augment=True), source.split("val", augment=False)


def build_training_splits(config: dict, dataroot=None, version: Optional[str] = None):
    """(train with augmentation, dev or None, val) from one data source: dev (``data.dev_fraction``) is what
    training selects its checkpoint on; val is only evaluated once the selection is done."""
    source = build_source(config, dataroot, version)
    dev = source.split("dev", augment=False) if getattr(source, "dev_fraction", 0.0) else None
    return source.split("train", augment=True), dev, source.split("val", augment=False)
