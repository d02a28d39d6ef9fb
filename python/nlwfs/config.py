"""Immutable configuration of a simulated AO system, with named presets.

All fields are SI units (metres, seconds, radians at the sensing wavelength) unless the name says
otherwise (``_lod``: lambda/D; ``_pitch``: actuator pitches; ``_deg``: degrees).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import numbers
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from . import _native

__all__ = ["Config", "PRESETS"]

#: Integer fields are unsigned 64-bit in the core; larger values are refused by name here.
_MAX_INT = 2**63 - 1


@dataclass(frozen=True)
class Config:
    """One simulated system: telescope, g-ODWFS, deformable mirror, noise, atmosphere, loop.

    Build it from a preset, ``Config.preset("paper", beta=1.0)``, and derive variants with
    ``config.replace(photons=1e4)``. Invalid values raise ``ValueError`` naming the field.
    """

    name: str = "paper"
    # Telescope and sensor (Landman & Haffert 2020, Table 1).
    wavelength_m: float = 1e-6
    diameter_m: float = 8.0
    pupil_pixels: int = 256
    output_pixels: int = 64
    beta: float = 1.0 / 3.0
    filter_halfwidth_lod: float = 50.0
    focal_sampling: float = 2.0
    # Deformable mirror.
    actuators_across: int = 32
    influence_sigma_pitch: float = 1.0
    influence_cutoff_pitch: float = 3.0
    # Photon noise: photons per frame shared by the four pupil images.
    photons: float = 1e6
    # Atmosphere (r0 given at r0_wavelength_m, scaled as lambda^(6/5)).
    r0_m: float = 0.2
    r0_wavelength_m: float = 550e-9
    outer_scale_m: float = 40.0
    wind_ms: float = 5.0
    wind_direction_deg: float = 0.0
    # Closed loop (leaky integrator, one frame of delay).
    loop_hz: float = 1000.0
    gain: float = 0.3
    leakage: float = 0.003
    iterations: int = 1000
    stroke_limit_rad: float = 300.0
    # Calibration and learning (used by the dataset, MVM and training stages).
    push_rad: float = 0.3
    extra: dict[str, Any] = field(default_factory=dict, compare=True, hash=False)

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if f.type in ("int",) or f.type is int:
                # numbers.Integral takes Python and NumPy integers (np.int64...), not bool.
                if isinstance(v, bool | np.bool_) or not isinstance(v, numbers.Integral):
                    if isinstance(v, numbers.Real) and not isinstance(v, bool | np.bool_):
                        fv = float(v)
                        if not math.isfinite(fv):
                            raise ValueError(f"config field `{f.name}` must be finite, got {v!r}")
                        if not fv.is_integer():
                            raise ValueError(
                                f"config field `{f.name}` must be an integer, got {v!r}"
                            )
                        v = int(fv)
                    else:
                        raise ValueError(f"config field `{f.name}` must be an integer, got {v!r}")
                v = int(v)
                if v < 1:
                    raise ValueError(f"config field `{f.name}` must be >= 1, got {v!r}")
                if v > _MAX_INT:
                    raise ValueError(f"config field `{f.name}` must be <= 2**63 - 1, got {v!r}")
                object.__setattr__(self, f.name, v)
            elif f.type in ("float",) or f.type is float:
                if isinstance(v, bool | np.bool_) or not isinstance(v, numbers.Real):
                    raise ValueError(f"config field `{f.name}` must be a number, got {v!r}")
                fv = float(v)
                if not math.isfinite(fv):
                    raise ValueError(f"config field `{f.name}` must be finite, got {v!r}")
                object.__setattr__(self, f.name, fv)
        if not (math.isfinite(self.push_rad) and self.push_rad > 0):
            raise ValueError(f"config field `push_rad` must be > 0, got {self.push_rad}")
        # The core checks every physical field and names the one at fault.
        _native.validate_config(self.core_json())

    # -- construction -------------------------------------------------------------------------
    @classmethod
    def preset(cls, name: str = "quick", **overrides: Any) -> Config:
        """A named preset (see ``nlwfs.PRESETS``) with optional field overrides."""
        if name not in PRESETS:
            raise ValueError(f"unknown preset {name!r}; choose one of {sorted(PRESETS)}")
        base = dict(PRESETS[name]["fields"])
        base["name"] = name
        _check_names(overrides)
        base.update(overrides)
        return cls(**base)

    def replace(self, **changes: Any) -> Config:
        """A copy with some fields changed (validated again)."""
        _check_names(changes)
        return dataclasses.replace(self, **changes)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Config:
        if not isinstance(d, dict):
            raise ValueError(f"a config must be a JSON object / dict, got {type(d).__name__}")
        _check_names(d)
        return cls(**d)

    @classmethod
    def from_json(cls, s: str) -> Config:
        try:
            d = json.loads(s)
        except (TypeError, ValueError) as e:
            raise ValueError(f"cannot parse config JSON: {e}") from None
        return cls.from_dict(d)

    # -- serialisation ------------------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), sort_keys=True)

    def core_json(self) -> str:
        """The JSON the Rust core reads (physical fields only)."""
        d = self.to_dict()
        d.pop("name")
        d.pop("extra")
        return json.dumps(d, sort_keys=True)

    def hash(self) -> str:
        """A short hash of the physical fields (neither the name nor the free-form ``extra``
        notes count); carried by datasets, MVM files and trained models so that mismatches are
        refused."""
        d = self.to_dict()
        d.pop("name")
        # `extra` holds user notes, not physics; it is hashed as empty so that the hashes of
        # existing configs (all with extra = {}) stay as they were.
        d["extra"] = {}
        blob = json.dumps(d, sort_keys=True, separators=(",", ":")).encode()
        return hashlib.sha256(blob).hexdigest()[:16]

    def sensor_hash(self) -> str:
        """Hash of the fields that define the sensor, DM and noise (not atmosphere or loop)."""
        keys = (
            "wavelength_m diameter_m pupil_pixels output_pixels beta filter_halfwidth_lod "
            "focal_sampling actuators_across influence_sigma_pitch influence_cutoff_pitch photons"
        ).split()
        d = {k: getattr(self, k) for k in keys}
        blob = json.dumps(d, sort_keys=True, separators=(",", ":")).encode()
        return hashlib.sha256(blob).hexdigest()[:16]

    # -- derived quantities -------------------------------------------------------------------
    @property
    def actuator_pitch_m(self) -> float:
        return self.diameter_m / self.actuators_across

    @property
    def r0_sensing_m(self) -> float:
        """r0 at the sensing wavelength (r0 ~ lambda^(6/5))."""
        return self.r0_m * (self.wavelength_m / self.r0_wavelength_m) ** 1.2


def _check_names(d: dict[str, Any]) -> None:
    names = {f.name for f in dataclasses.fields(Config)}
    unknown = sorted(set(d) - names)
    if unknown:
        raise ValueError(f"unknown config field(s) {unknown}; known fields: {sorted(names)}")


PRESETS: dict[str, dict[str, Any]] = {
    "paper": {
        "description": (
            "Landman & Haffert 2020 at full scale: D = 8 m, 1 um, 256 px pupil, 64 px per "
            "pupil image, 32 x 32 actuators (848 kept), hw = 50 lambda/D, q = 2, 1e6 photons."
        ),
        "fields": {},
    },
    "quick": {
        "description": (
            "CPU-sized: the paper's telescope, wavelength, filter and seeing, with 16 actuators "
            "across (216 kept), a 128 px pupil and 32 px per pupil image."
        ),
        "fields": {"pupil_pixels": 128, "output_pixels": 32, "actuators_across": 16},
    },
}
