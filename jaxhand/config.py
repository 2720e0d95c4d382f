"""TOML configs (``configs/*.toml``) read into typed, frozen settings.

Angles are degrees in files (keys say so: ``step_deg``), lengths mm. Unknown keys are
refused with the closest valid key suggested.
"""

from __future__ import annotations

import dataclasses
import difflib
from pathlib import Path

from .errors import ConfigError
from .files import read_toml
from .fit.api import FitSettings
from .fit.common import LMSettings, PaperSettings

__all__ = ["Config", "load_config", "DEFAULT_CONFIG"]

DEFAULT_CONFIG = Path(__file__).resolve().parent.parent / "configs" / "default.toml"


@dataclasses.dataclass(frozen=True)
class Config:
    fit: FitSettings = FitSettings()
    scene_pose: str = "paper-mp10"
    scene_rig: str = "4view"


def _frozen(v):
    """TOML arrays (nested too) as tuples: settings are hashable (static in ``jax.jit``)."""
    return tuple(_frozen(x) for x in v) if isinstance(v, list) else v


def _build(cls, table: dict, where: str):
    names = {f.name: f for f in dataclasses.fields(cls)}
    kw = {}
    for k, v in table.items():
        if k not in names:
            close = difflib.get_close_matches(k, names, n=1)
            hint = f"; did you mean {close[0]!r}?" if close else ""
            raise ConfigError(f"{where}: unknown key {k!r}{hint} (allowed: {sorted(names)})")
        kw[k] = _frozen(v)
    try:
        return cls(**kw)
    except (TypeError, ValueError) as e:
        raise ConfigError(f"{where}: {e}") from None


def load_config(path=None) -> Config:
    """Read a config file (``None``: ``configs/default.toml`` if present, else defaults)."""
    if path is None:
        if not DEFAULT_CONFIG.exists():
            return Config()
        path = DEFAULT_CONFIG
    p = Path(path)
    doc = read_toml(p, what="config")
    allowed = {"scene", "fit", "paper", "lm"}
    for k in doc:
        if k not in allowed:
            close = difflib.get_close_matches(k, allowed, n=1)
            raise ConfigError(f"config {p}: unknown table [{k}]" + (f"; did you mean [{close[0]}]?" if close else ""))
    scene = doc.get("scene", {})
    bad = set(scene) - {"pose", "rig"}
    if bad:
        raise ConfigError(f"config {p}: [scene] unknown key(s) {sorted(bad)} (allowed: pose, rig)")
    paper = _build(PaperSettings, doc.get("paper", {}), f"config {p} [paper]")
    lm = _build(LMSettings, doc.get("lm", {}), f"config {p} [lm]")
    fit_tab = dict(doc.get("fit", {}))
    fit = _build(FitSettings, {**fit_tab, "paper": paper, "lm": lm}, f"config {p} [fit]")
    return Config(fit=fit, scene_pose=scene.get("pose", "paper-mp10"), scene_rig=scene.get("rig", "4view"))
