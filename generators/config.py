"""The generator's sampling configuration: TOML loading, validation and the distribution grammar.

A config is ``generators/default.toml`` with a user file merged over it (tables merge key by
key). Every key is checked against :data:`SCHEMA`, so a typo is an error that names the key,
not a silently ignored setting. Distributions are plain values (see default.toml's header):
a constant, ``[lo, hi]`` for uniform, or a table with ``dist = ...``. :func:`draw` samples one
from an explicit ``np.random.Generator``.
"""

from __future__ import annotations

import copy
import hashlib
import json
import math
from pathlib import Path
from typing import Any

import numpy as np

try:  # Python 3.11+ (Blender 4.2+ ships 3.11)
    import tomllib
except ModuleNotFoundError:  # pragma: no cover - Python 3.10
    import tomli as tomllib  # type: ignore[no-redef]

DEFAULT_CONFIG = Path(__file__).resolve().with_name("default.toml")
CONFIG_VERSION = 1


class ConfigError(ValueError):
    """A config file that cannot be read or holds an unknown key or an invalid value."""


# kind of every key: dist (a distribution), prob (float in [0, 1]), bool, str, int, float,
# colors (list of sRGB triples), strs (list of strings), choice:<a|b|c> (one of the strings)
SCHEMA: dict[str, dict[str, str]] = {
    "identity": {"shape_scale": "dist", "attributes_prob": "prob", "age_years": "dist", "gender": "dist",
                 "weight": "dist", "muscle": "dist", "ethnic_mix_concentration": "float"},
    "expression": {"mode": "dist", "prior_scale": "dist", "preset_count": "dist", "preset_weight": "dist",
                   "preset_exclude": "strs"},
    "pose": {
        **{f"{j}_{a}_deg": "dist" for j in ("neck", "head") for a in ("pitch", "yaw", "roll")},
        "jaw_open_prob": "prob", "jaw_open": "dist", "jaw_side": "dist",
        "gaze_yaw_deg": "dist", "gaze_pitch_deg": "dist",
        "blink_prob": "prob", "blink_lid": "dist", "lid_upper": "dist", "lid_lower": "dist",
        "tongue_curl": "dist", "tongue_side": "dist",
    },
    "appearance": {
        "skin_tone": "dist", "skin_tone_ramp": "colors", "skin_jitter": "float", "skin_roughness": "dist",
        "iris_palette": "colors", "iris_jitter": "float", "teeth_yellow": "dist", "teeth_brightness": "dist",
        "brow_palette": "colors", "brow_jitter": "float", "brow_density": "dist",
    },
    "camera": {
        "yaw_deg": "dist", "pitch_deg": "dist", "roll_deg": "dist", "focal_mm": "dist", "sensor_mm": "float",
        "face_fraction": "dist", "distance_m": "dist", "jitter": "dist",
    },
    "lighting": {
        "builtin_hdris": "bool", "hdri_dirs": "strs", "hdri_rotation_deg": "dist", "hdri_strength": "dist",
        "extra_lights": "dist", "light_azimuth_deg": "dist", "light_elevation_deg": "dist",
        "light_distance_m": "dist", "light_power_w": "dist", "light_size_m": "dist", "light_temperature_k": "dist",
    },
    "background": {"hdri_visible_prob": "prob", "color": "dist", "color_tint": "float", "transparent": "bool"},
    "render": {
        "engine": "choice:cycles|eevee", "resolution": "int", "samples": "int", "denoise": "bool",
        "device": "choice:auto|cpu|gpu", "eevee_shadows": "bool", "eevee_probe_resolution": "choice:128|256|512|1024|2048|4096",
        "view_transform": "str", "world_map_resolution": "int",
        "denoise_prefilter": "choice:fast|accurate|none", "denoise_quality": "choice:high|balanced|fast",
    },
}
#: keys that may be absent from a resolved config
OPTIONAL = {("camera", "distance_m")}

DIST_KEYS = {
    "uniform": {"low", "high"},
    "loguniform": {"low", "high"},
    "normal": {"mean", "std"},
    "truncnormal": {"mean", "std", "low", "high"},
    "choice": {"values", "p"},
    "bernoulli": {"p"},
}
_REQUIRED = {"choice": {"values"}}


def _merge(base: dict, over: dict, where: str = "") -> dict:
    out = copy.deepcopy(base)
    for k, v in over.items():
        if isinstance(v, dict) and isinstance(out.get(k), dict) and "dist" not in v:
            out[k] = _merge(out[k], v, f"{where}{k}.")
        else:
            out[k] = copy.deepcopy(v)
    return out


def _read_toml(path: Path) -> dict:
    try:
        with open(path, "rb") as f:
            return tomllib.load(f)
    except FileNotFoundError:
        raise ConfigError(f"{path}: config file not found") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: not valid TOML: {exc}") from None


def load_config(path: str | Path | None = None, overrides: dict | None = None) -> dict:
    """The resolved config: default.toml, then ``path`` merged over it, then ``overrides``.

    Raises ConfigError naming the file and key for unknown keys or invalid values.
    """
    cfg = _read_toml(DEFAULT_CONFIG)
    where = str(DEFAULT_CONFIG)
    if path is not None:
        user = _read_toml(Path(path))
        cfg = _merge(cfg, user)
        where = str(path)
    if overrides:
        cfg = _merge(cfg, overrides)
    validate(cfg, where)
    return cfg


def validate(cfg: dict, where: str = "config") -> None:
    """Check every key and value of a resolved config against :data:`SCHEMA`."""
    version = cfg.get("version", CONFIG_VERSION)
    if version != CONFIG_VERSION:
        raise ConfigError(f"{where}: config version {version!r} is not supported (this generator reads {CONFIG_VERSION})")
    for section in cfg:
        if section == "version":
            continue
        if section not in SCHEMA:
            raise ConfigError(f"{where}: unknown section [{section}]; sections are {sorted(SCHEMA)}")
        if not isinstance(cfg[section], dict):
            raise ConfigError(f"{where}: [{section}] must be a table")
    for section, keys in SCHEMA.items():
        table = cfg.get(section, {})
        for k in table:
            if k not in keys:
                raise ConfigError(f"{where}: unknown key {section}.{k}; keys of [{section}] are {sorted(keys)}")
        for k, kind in keys.items():
            if k not in table:
                if (section, k) in OPTIONAL:
                    continue
                raise ConfigError(f"{where}: missing key {section}.{k}")
            _check_value(table[k], kind, f"{where}: {section}.{k}")


def _check_value(v: Any, kind: str, name: str) -> None:
    def num(x) -> bool:
        return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)

    if kind == "dist":
        check_dist(v, name)
    elif kind == "prob":
        if not num(v) or not 0.0 <= v <= 1.0:
            raise ConfigError(f"{name} must be a probability in [0, 1], got {v!r}")
    elif kind == "bool":
        if not isinstance(v, bool):
            raise ConfigError(f"{name} must be true or false, got {v!r}")
    elif kind == "int":
        if isinstance(v, bool) or not isinstance(v, int) or v <= 0:
            raise ConfigError(f"{name} must be a positive integer, got {v!r}")
    elif kind == "float":
        if not num(v) or v < 0:
            raise ConfigError(f"{name} must be a non-negative number, got {v!r}")
    elif kind == "str":
        if not isinstance(v, str) or not v:
            raise ConfigError(f"{name} must be a non-empty string, got {v!r}")
    elif kind == "strs":
        if not isinstance(v, list) or not all(isinstance(s, str) for s in v):
            raise ConfigError(f"{name} must be a list of strings, got {v!r}")
    elif kind == "colors":
        if (not isinstance(v, list) or not v or not all(isinstance(c, list) and len(c) == 3 and all(num(x) and 0 <= x <= 1 for x in c)
                                                          for c in v)):
            raise ConfigError(f"{name} must be a non-empty list of [r, g, b] sRGB colours in [0, 1], got {v!r}")
    elif kind.startswith("choice:"):
        options = kind.split(":", 1)[1].split("|")
        if v not in options:
            raise ConfigError(f"{name} must be one of {options}, got {v!r}")
    else:  # pragma: no cover - schema typo
        raise AssertionError(kind)


def check_dist(spec: Any, name: str = "distribution") -> None:
    """Raise ConfigError unless ``spec`` is a valid distribution (see the module docstring)."""
    def num(x) -> bool:
        return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)

    if num(spec) or isinstance(spec, (bool, str)):
        return
    if isinstance(spec, list):
        if len(spec) != 2 or not all(num(x) for x in spec) or spec[0] > spec[1]:
            raise ConfigError(f"{name}: a list means uniform [lo, hi] with lo <= hi, got {spec!r}")
        return
    if not isinstance(spec, dict) or "dist" not in spec:
        raise ConfigError(f"{name}: expected a number, [lo, hi] or a table with dist = ..., got {spec!r}")
    kind = spec["dist"]
    if kind not in DIST_KEYS:
        raise ConfigError(f"{name}: unknown dist {kind!r}; known: {sorted(DIST_KEYS)}")
    extra = set(spec) - {"dist"} - DIST_KEYS[kind]
    missing = (_REQUIRED.get(kind) or DIST_KEYS[kind]) - set(spec)
    if extra or missing:
        raise ConfigError(f"{name}: dist {kind!r} takes {sorted(DIST_KEYS[kind])}; "
                          f"unknown {sorted(extra)}, missing {sorted(missing)}")
    if kind == "choice":
        vals = spec["values"]
        if not isinstance(vals, list) or not vals:
            raise ConfigError(f"{name}: choice values must be a non-empty list")
        if "p" in spec:
            p = spec["p"]
            if (not isinstance(p, list) or len(p) != len(vals) or not all(num(x) and x >= 0 for x in p)
                    or not math.isclose(sum(p), 1.0, abs_tol=1e-6)):
                raise ConfigError(f"{name}: choice p must be {len(vals)} non-negative numbers summing to 1, got {p!r}")
        return
    for k in DIST_KEYS[kind]:
        if not num(spec[k]):
            raise ConfigError(f"{name}: {k} must be a finite number, got {spec[k]!r}")
    if kind in ("uniform", "loguniform", "truncnormal") and spec["low"] > spec["high"]:
        raise ConfigError(f"{name}: low > high")
    if kind == "loguniform" and spec["low"] <= 0:
        raise ConfigError(f"{name}: loguniform needs low > 0")
    if kind in ("normal", "truncnormal") and spec["std"] < 0:
        raise ConfigError(f"{name}: std must be >= 0")
    if kind == "bernoulli" and not 0 <= spec["p"] <= 1:
        raise ConfigError(f"{name}: p must be in [0, 1]")
    if kind == "truncnormal" and spec["std"] > 0:
        # the acceptance rate must not be vanishingly small
        lo = (spec["low"] - spec["mean"]) / spec["std"]
        hi = (spec["high"] - spec["mean"]) / spec["std"]
        mass = 0.5 * (math.erf(hi / math.sqrt(2)) - math.erf(lo / math.sqrt(2)))
        if mass < 1e-3:
            raise ConfigError(f"{name}: truncnormal keeps only {mass:.2g} of the normal's mass")


def draw(spec: Any, rng: np.random.Generator):
    """One value from a distribution spec (already validated)."""
    if isinstance(spec, bool) or isinstance(spec, str):
        return spec
    if isinstance(spec, (int, float)):
        return float(spec)
    if isinstance(spec, list):
        return float(rng.uniform(spec[0], spec[1]))
    kind = spec["dist"]
    if kind == "uniform":
        return float(rng.uniform(spec["low"], spec["high"]))
    if kind == "loguniform":
        return float(math.exp(rng.uniform(math.log(spec["low"]), math.log(spec["high"]))))
    if kind == "normal":
        return float(rng.normal(spec["mean"], spec["std"]))
    if kind == "truncnormal":
        if spec["std"] == 0:
            return float(min(max(spec["mean"], spec["low"]), spec["high"]))
        while True:
            x = float(rng.normal(spec["mean"], spec["std"]))
            if spec["low"] <= x <= spec["high"]:
                return x
    if kind == "choice":
        vals = spec["values"]
        k = int(rng.choice(len(vals), p=spec.get("p")))
        v = vals[k]
        return float(v) if isinstance(v, float) else v
    if kind == "bernoulli":
        return bool(rng.random() < spec["p"])
    raise ConfigError(f"unknown dist {kind!r}")  # pragma: no cover - validated


def config_hash(cfg: dict) -> str:
    """SHA-256 of the canonical JSON of a resolved config (what the manifest pins)."""
    return hashlib.sha256(json.dumps(cfg, sort_keys=True, separators=(",", ":")).encode()).hexdigest()
