"""The synthetic town: procedural maps (:mod:`.maps`), traffic (:mod:`.traffic`), the expert
ego (:mod:`.expert`), scenarios (:mod:`.scenarios`), the world stepping and logging
(:mod:`.world`) and batch generation / the ``vlmp synth`` CLI (:mod:`.generate`).

Main entry points::

    simulate_log(cfg: SynthConfig, log_index: int) -> SimResult   # truth + recorded Log, extras, sidecar
    generate(cfg, out_dir, fmt="store", progress=True) -> list[Path]
    synth_main(argv) -> int
"""

from __future__ import annotations

import importlib
from typing import Any

from drivecore.synth.config import MapConfig, SynthConfig

__all__ = ["MapConfig", "SimResult", "SynthConfig", "build_town", "generate", "simulate_log", "synth_main"]


def __getattr__(name: str) -> Any:  # lazy, so that importing the config stays cheap
    # import_module, not ``from drivecore.synth import x``: that form looks the name up on this
    # package first, which comes back here before the submodule exists (endless recursion)
    if name in ("simulate_log", "SimResult"):
        return getattr(importlib.import_module("drivecore.synth.world"), name)
    if name in ("generate", "synth_main"):
        return getattr(importlib.import_module("drivecore.synth.generate"), name)
    if name == "build_town":
        from drivecore.synth.maps import build_town

        return build_town
    raise AttributeError(name)
