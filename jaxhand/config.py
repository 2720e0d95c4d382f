"""TOML configs (``configs/*.toml``) read into typed, frozen settings.

Angles are degrees in files (keys say so: ``step_deg``), lengths mm. Unknown keys are
refused with the closest valid key suggested.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

from .errors import ConfigError, JaxhandError
from .files import check_keys, read_toml
from .fit import FitSettings, LMSettings, PaperSettings
from .fit.settings import InitSettings

__all__ = ["Config", "load_config", "build_settings", "DEFAULT_CONFIG"]

DEFAULT_CONFIG = Path(__file__).resolve().parent.parent / "configs" / "default.toml"


@dataclasses.dataclass(frozen=True)
class Config:
    fit: FitSettings = FitSettings()
    scene_pose: str = "paper-mp10"
    scene_rig: str = "4view"


def _frozen(v):
    """TOML arrays (nested too) as tuples: settings are hashable (static in ``jax.jit``)."""
    return tuple(_frozen(x) for x in v) if isinstance(v, list) else v


def build_settings(cls, table, where: str, **extra):
    """A frozen settings dataclass ``cls`` from a TOML table: the one builder of jaxhand's
    configs (fit configs and sweep configs alike).

    Unknown keys are refused with the closest valid key suggested; arrays (nested too)
    become tuples; an integer where the field's default is a float becomes a float (``1``
    and ``1.0`` are the same setting and hash alike); ``extra`` keyword arguments are
    passed as they are (and may not be given in the table). Any error the class raises is
    a :class:`ConfigError` prefixed by ``where``."""
    if not isinstance(table, dict):
        raise ConfigError(f"{where}: expected a table, got {type(table).__name__}")
    fields = {f.name: f for f in dataclasses.fields(cls)}
    check_keys(table, [n for n in fields if n not in extra], where, error=ConfigError)
    kw = {}
    for k, v in table.items():
        default = fields[k].default
        v = _frozen(v)
        if isinstance(default, float) and isinstance(v, int) and not isinstance(v, bool):
            v = float(v)
        kw[k] = v
    kw.update(extra)
    try:
        return cls(**kw)
    except (TypeError, ValueError, JaxhandError) as e:
        raise ConfigError(f"{where}: {e}") from None


def load_config(path=None) -> Config:
    """Read a config file (``None``: ``configs/default.toml`` if present, else defaults)."""
    if path is None:
        if not DEFAULT_CONFIG.exists():
            return Config()
        path = DEFAULT_CONFIG
    p = Path(path)
    doc = read_toml(p, what="config")
    check_keys(doc, ("scene", "fit", "paper", "lm", "init"), f"config {p}", error=ConfigError, what="table")
    scene = doc.get("scene", {})
    check_keys(scene, ("pose", "rig"), f"config {p} [scene]", error=ConfigError)
    paper = build_settings(PaperSettings, doc.get("paper", {}), f"config {p} [paper]")
    lm = build_settings(LMSettings, doc.get("lm", {}), f"config {p} [lm]")
    init = build_settings(InitSettings, doc.get("init", {}), f"config {p} [init]")
    fit_tab = dict(doc.get("fit", {}))
    fit = build_settings(FitSettings, fit_tab, f"config {p} [fit]", paper=paper, lm=lm, init=init)
    return Config(fit=fit, scene_pose=scene.get("pose", "paper-mp10"), scene_rig=scene.get("rig", "4view"))
