"""One builder pattern for every family of parts (point encoder, BEV backbone, text encoder, fusion, head,
loss, model type, dataset), after mmdetection3d's Registry but kept small.

A family is a :class:`Registry` named after its config path (``model.point_encoder``); each member
registers under its ``type``. ``build(cfg, *args)`` picks the member by ``cfg["type"]`` (or the family's
default), checks the remaining keys against the builder's signature and calls it, so a bad ``type`` or a
bad key is a ``ValueError`` that names the config path, and an error raised while building is never
mistaken for a config error.
"""
from __future__ import annotations

import inspect
from typing import Any, Callable, Mapping, Optional


def call_with_config(builder: Callable, path: str, *args, **kwargs) -> Any:
    """``builder(*args, **kwargs)``, with arguments that do not fit its signature reported as a ValueError
    naming ``path`` (the config section the keyword arguments came from)."""
    try:
        inspect.signature(builder).bind(*args, **kwargs)
    except TypeError as e:
        raise ValueError(f"{path}: {e}") from None
    return builder(*args, **kwargs)


class Registry:
    """``type`` name -> builder for one config section."""

    def __init__(self, path: str, default: Optional[str] = None):
        self.path = path
        self.default = default
        self._builders: dict[str, Callable] = {}

    def register(self, name: str, builder: Optional[Callable] = None):
        """``registry.register("pillars", PillarEncoder)``, or as a decorator ``@registry.register("pillars")``."""
        def add(fn: Callable) -> Callable:
            if name in self._builders:
                raise ValueError(f"{self.path}: type {name!r} is registered twice")
            self._builders[name] = fn
            return fn

        return add if builder is None else add(builder)

    @property
    def names(self) -> list[str]:
        return sorted(self._builders)

    def __contains__(self, name: str) -> bool:
        return name in self._builders

    def get(self, name: Optional[str], path: Optional[str] = None) -> Callable:
        if name not in self._builders:
            raise ValueError(f"{path or self.path}.type must be one of {self.names}, got {name!r}")
        return self._builders[name]

    def type_of(self, cfg: Optional[Mapping], path: Optional[str] = None) -> str:
        """The member a section selects (its ``type``, else the default); raises naming the path."""
        path = path or self.path
        if cfg is not None and not isinstance(cfg, Mapping):
            raise ValueError(f"{path} must be a mapping, got {cfg!r}")
        name = (cfg or {}).get("type", self.default)
        self.get(name, path)
        return name

    def build(self, cfg: Optional[Mapping], *args, path: Optional[str] = None, **kwargs) -> Any:
        """Build the member ``cfg`` selects: ``builder(*args, **kwargs, **keys of cfg other than type)``."""
        path = path or self.path
        name = self.type_of(cfg, path)
        params = {k: v for k, v in (cfg or {}).items() if k != "type"}
        clash = sorted(set(params) & set(kwargs))
        if clash:
            raise ValueError(f"{path} ({name}): keys {clash} are set by the model, not the config")
        return call_with_config(self._builders[name], f"{path} ({name})", *args, **kwargs, **params)
