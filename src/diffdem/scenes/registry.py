"""The scenes by name: each kind's config reader and builder, so that code which takes a
scene's name (a command, a study, a sweep) reads and builds any of them the same way.

>>> from diffdem.scenes.registry import SCENES, build
>>> sorted(SCENES)
['bowl', 'drop', 'drum']
>>> build("drum", None, {("media", "count"): 20}).name  # the default drum, 20 spheres
'drum'
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

from diffdem.errors import InputError


class Kind(NamedTuple):
    """A kind of scene: ``load(path or None, overrides) -> config`` (validated; None: the
    defaults) and ``build(config) -> scene`` (a :class:`diffdem.scene.Scene` for a
    many-particle scene; the drop test, a closed-form scene of one sphere, builds its
    ``(DropParams, DropSetup)``)."""

    load: Callable
    build: Callable
    docs: str  # the page that lists its keys


def _load_drop(path, overrides=None):
    from diffdem.config import load_drop_config

    if overrides:
        raise InputError("the drop scene takes no key overrides here: set them in its TOML")
    return load_drop_config(path)


def _build_drop(cfg):
    return cfg.params, cfg.setup


def _load_bowl(path, overrides=None):
    from diffdem.config import load_bowl_config

    return load_bowl_config(path, overrides)


def _build_bowl(cfg):
    from diffdem.scenes import bowl

    return bowl.scene(cfg)


def _load_drum(path, overrides=None):
    from diffdem.scenes import drum

    return drum.load(path, overrides)


def _build_drum(cfg):
    from diffdem.scenes import drum

    return drum.scene(cfg)


#: scene name -> its kind
SCENES = {"drop": Kind(_load_drop, _build_drop, "docs/drop.md"),
          "bowl": Kind(_load_bowl, _build_bowl, "docs/bowl.md"),
          "drum": Kind(_load_drum, _build_drum, "docs/drum.md")}


def build(name: str, path=None, overrides: dict | None = None):
    """The scene ``name`` read from ``path`` (None: its defaults) with ``overrides``
    ({(table, key): value}) and built once; InputError for a name no scene has."""
    if name not in SCENES:
        raise InputError(f"no scene named {name!r}; the scenes are {', '.join(sorted(SCENES))}")
    kind = SCENES[name]
    return kind.build(kind.load(path, overrides))
