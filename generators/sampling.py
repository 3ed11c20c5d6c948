"""What one sample is: every random choice of sample ``i``, drawn from ``(seed, i)`` only (NumPy).

``draw_sample(cfg, seed, index, source, hdris)`` is deterministic. It splits
``SeedSequence([seed, index])`` into one stream per section (:data:`STREAMS`, in this fixed
order), so sample 37 is the same whether it is rendered alone, in a shard, or after 36 others,
and a change to one section's distributions leaves what the other sections draw untouched.
No global random state is used anywhere.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from blender_addon.posing import PoseControls
from generators.config import draw

STREAMS = ("identity", "expression", "pose", "appearance", "camera", "lighting", "background", "render")
TEETH_WHITE = np.array([0.95, 0.93, 0.88])
TEETH_YELLOW = np.array([0.86, 0.74, 0.48])


def sample_streams(seed: int, index: int) -> dict[str, np.random.Generator]:
    """One independent generator per section for sample ``index`` of a run with ``seed``."""
    if seed < 0 or index < 0:
        raise ValueError(f"seed and index must be >= 0, got {seed}, {index}")
    children = np.random.SeedSequence([int(seed), int(index)]).spawn(len(STREAMS))
    return {name: np.random.default_rng(c) for name, c in zip(STREAMS, children, strict=True)}


@dataclass(frozen=True)
class CameraDraw:
    """Camera placement around the face centre (angles in degrees, see default.toml)."""

    yaw_deg: float
    pitch_deg: float
    roll_deg: float
    focal_mm: float
    sensor_mm: float
    face_fraction: float | None
    distance_m: float | None
    jitter: tuple[float, float]


@dataclass(frozen=True)
class LightDraw:
    """An extra area light: direction around the head, distance, power and colour (linear RGB)."""

    azimuth_deg: float
    elevation_deg: float
    distance_m: float
    power_w: float
    size_m: float
    temperature_k: float
    color: tuple[float, float, float]


@dataclass(frozen=True)
class SampleDraw:
    """Every random choice of one sample. Arrays are float32 codes (empty without G)."""

    index: int
    seed: int
    shape: np.ndarray
    expression: np.ndarray
    identity_mode: str  # "prior" | "attributes" | "template" (no geometry model)
    attributes: dict  # attribute targets of an attribute-constrained identity (age in years)
    expression_mode: str
    expression_scale: float
    presets: dict
    preset_pose: np.ndarray | None  # (J, 3) axis-angle articulation of the preset mix (jaw, eyes), or None
    pose: PoseControls
    skin_tone: tuple[float, float, float]
    skin_roughness: float
    iris_color: tuple[float, float, float]
    teeth_color: tuple[float, float, float]
    brow_color: tuple[float, float, float]
    brow_density: float
    camera: CameraDraw
    hdri: str
    hdri_rotation_deg: float
    hdri_strength: float
    lights: tuple[LightDraw, ...]
    background: str  # "hdri" | "color" | "transparent"
    background_color: tuple[float, float, float]
    render_seed: int
    notes: dict = field(default_factory=dict)

    def to_json(self) -> dict:
        d = asdict(self)
        d["shape"] = [float(x) for x in self.shape]
        d["expression"] = [float(x) for x in self.expression]
        d["preset_pose"] = None if self.preset_pose is None else np.asarray(self.preset_pose, float).tolist()
        d["pose"] = {k: float(v) for k, v in asdict(self.pose).items()}
        d["hdri"] = Path(self.hdri).name
        return d


def _deg(x: float) -> float:
    return math.radians(float(x))


def blackbody_rgb(kelvin: float) -> tuple[float, float, float]:
    """Approximate sRGB colour of a black body (Tanner Helland's fit), normalised to max 1, as linear RGB."""
    t = float(kelvin) / 100.0
    r = 255.0 if t <= 66 else 329.698727446 * (t - 60) ** -0.1332047592
    g = 99.4708025861 * math.log(t) - 161.1195681661 if t <= 66 else 288.1221695283 * (t - 60) ** -0.0755148492
    b = 255.0 if t >= 66 else (0.0 if t <= 19 else 138.5177312231 * math.log(t - 10) - 305.0447927307)
    srgb = np.clip(np.array([r, g, b]) / 255.0, 0.0, 1.0)
    lin = np.where(srgb <= 0.04045, srgb / 12.92, ((srgb + 0.055) / 1.055) ** 2.4)
    lin = lin / lin.max()
    return tuple(float(x) for x in lin)


def _ramp(anchors, t: float) -> np.ndarray:
    a = np.asarray(anchors, np.float64)
    x = np.clip(t, 0.0, 1.0) * (len(a) - 1)
    k = min(int(x), len(a) - 2) if len(a) > 1 else 0
    if len(a) == 1:
        return a[0]
    return a[k] + (x - k) * (a[k + 1] - a[k])


def _rgb(x) -> tuple[float, float, float]:
    return tuple(float(v) for v in np.clip(x, 0.0, 1.0))


def _identity_targets(cfg: dict, rng: np.random.Generator) -> dict:
    """Attribute targets of an attribute-constrained identity ({} when no attribute is drawn)."""
    c = cfg["identity"]
    t = {}
    for key, name in (("age_years", "age"), ("gender", "gender"), ("weight", "weight"), ("muscle", "muscle")):
        v = draw(c[key], rng)
        if isinstance(v, float) and math.isfinite(v):
            t[name] = float(np.clip(v, 1.0, 90.0)) if name == "age" else float(np.clip(v, 0.0, 1.0))
    alpha = float(c["ethnic_mix_concentration"])
    if alpha > 0:  # proportions of the three MakeHuman groups from a symmetric Dirichlet
        mix = rng.dirichlet([alpha] * 3)
        t.update(african=float(mix[0]), asian=float(mix[1]), caucasian=float(mix[2]))
    return t


def _preset_allowed(name: str, exclude) -> bool:
    from fnmatch import fnmatchcase

    return not any(fnmatchcase(name, pat) for pat in exclude)


def draw_codes(cfg: dict, source, rng_id: np.random.Generator, rng_ex: np.random.Generator) -> dict:
    """Codes of one sample through the model adapter.

    Returns {"shape" (S,), "expression" (E,), "identity_mode", "attributes", "expression_mode",
    "expression_scale", "presets", "preset_pose" (J, 3) or None, "notes"}. Identities are drawn
    from G's N(0, I) prior, optionally constrained to attribute targets (the prior conditioned on
    the predicted attributes, ``sphear_core.geometry.controls.set_attributes``). Expressions are
    neutral, a prior draw, or a mix of ARKit presets, whose articulation (jaw, eyes) comes back
    as ``preset_pose`` for the rig rather than being baked into the mesh.
    """
    notes: dict = {}
    shape = np.zeros(source.shape_dim, np.float32)
    expression = np.zeros(source.expression_dim, np.float32)
    preset_pose = None
    scale_s = float(draw(cfg["identity"]["shape_scale"], rng_id))
    id_mode = "prior" if rng_id.random() >= cfg["identity"]["attributes_prob"] else "attributes"
    targets = _identity_targets(cfg, rng_id) if id_mode == "attributes" else {}
    if source.has_geometry:
        shape = (source.sample(rng_id).shape * np.float32(scale_s)).astype(np.float32)
        model = getattr(source.geometry, "model", None)
        if targets:
            try:
                from sphear_core.geometry import controls

                shape = np.asarray(controls.set_attributes(model, shape[None], targets)[0], np.float32)
            except Exception as exc:  # a model without attribute directions: say so, keep the prior draw
                notes["identity"] = f"attribute targets not applied ({type(exc).__name__}: {exc}); prior identity"
                id_mode, targets = "prior", {}
    else:
        notes["identity"] = "geometry model not installed: the template's identity"
        id_mode, targets = "template", {}
    mode = str(draw(cfg["expression"]["mode"], rng_ex))
    scale, presets = 0.0, {}
    if mode not in ("neutral", "prior", "presets"):
        raise ValueError(f"expression.mode must draw neutral, prior or presets, got {mode!r}")
    if not source.has_geometry and mode != "neutral":
        notes["expression"] = f"{mode} requested; the geometry model is not installed, so the expression is neutral"
        mode = "neutral"
    if mode == "prior":
        scale = float(draw(cfg["expression"]["prior_scale"], rng_ex))
        expression = (source.sample(rng_ex).expression * np.float32(scale)).astype(np.float32)
    elif mode == "presets":
        names = [n for n in source.preset_names if _preset_allowed(n, cfg["expression"]["preset_exclude"])]
        if not names:
            notes["expression"] = "presets requested; the geometry model has no (allowed) expression presets, so neutral"
            mode = "neutral"
        else:
            k = int(draw(cfg["expression"]["preset_count"], rng_ex))
            k = max(1, min(k, len(names)))
            picked = rng_ex.choice(len(names), size=k, replace=False)
            presets = {names[int(j)]: float(draw(cfg["expression"]["preset_weight"], rng_ex)) for j in sorted(picked)}
            expression = np.asarray(source.expression_from_presets(presets), np.float32)
            pose_fn = getattr(source, "preset_pose", None)
            preset_pose = None if pose_fn is None else pose_fn(presets)
            if preset_pose is not None:
                preset_pose = np.asarray(preset_pose, np.float32)
                if np.abs(preset_pose).max() < 1e-5:  # no articulation (float round-off of the mix only)
                    preset_pose = None
    return {"shape": shape, "expression": expression, "identity_mode": id_mode, "attributes": targets,
            "expression_mode": mode, "expression_scale": scale, "presets": presets, "preset_pose": preset_pose,
            "notes": notes}


def draw_pose(cfg: dict, rng: np.random.Generator) -> PoseControls:
    p = cfg["pose"]
    vals = {}
    for j in ("neck", "head"):
        for a in ("pitch", "yaw", "roll"):
            vals[f"{j}_{a}"] = _deg(draw(p[f"{j}_{a}_deg"], rng))
    open_ = rng.random() < p["jaw_open_prob"]
    jaw = float(draw(p["jaw_open"], rng))
    vals["jaw_open"] = float(np.clip(jaw, 0.0, 1.0)) if open_ else 0.0
    vals["jaw_side"] = float(np.clip(draw(p["jaw_side"], rng), -1.0, 1.0))
    vals["gaze_yaw"] = _deg(draw(p["gaze_yaw_deg"], rng))
    vals["gaze_pitch"] = _deg(draw(p["gaze_pitch_deg"], rng))
    blink = rng.random() < p["blink_prob"]
    lid_blink = float(draw(p["blink_lid"], rng))
    lid_open = float(draw(p["lid_upper"], rng))
    vals["lid_upper"] = float(np.clip(lid_blink if blink else lid_open, 0.0, 1.0))
    vals["lid_lower"] = float(np.clip(draw(p["lid_lower"], rng), 0.0, 1.0))
    vals["tongue_curl"] = float(np.clip(draw(p["tongue_curl"], rng), -1.0, 1.0))
    vals["tongue_side"] = float(np.clip(draw(p["tongue_side"], rng), -1.0, 1.0))
    return PoseControls(**vals)


def draw_appearance(cfg: dict, rng: np.random.Generator) -> dict:
    a = cfg["appearance"]
    tone = _ramp(a["skin_tone_ramp"], float(draw(a["skin_tone"], rng)))
    tone = tone * (1.0 + rng.normal(0.0, a["skin_jitter"], 3))  # relative, so dark tones keep their hue
    rough = float(np.clip(draw(a["skin_roughness"], rng), 0.0, 1.0))
    pal = a["iris_palette"]
    iris = np.asarray(pal[int(rng.integers(len(pal)))], np.float64) + rng.normal(0.0, a["iris_jitter"], 3)
    y = float(np.clip(draw(a["teeth_yellow"], rng), 0.0, 1.0))
    b = float(np.clip(draw(a["teeth_brightness"], rng), 0.0, 1.0))
    teeth = (TEETH_WHITE + y * (TEETH_YELLOW - TEETH_WHITE)) * b
    bpal = a["brow_palette"]
    brow = np.asarray(bpal[int(rng.integers(len(bpal)))], np.float64) * (1.0 + rng.normal(0.0, a["brow_jitter"], 3))
    density = float(np.clip(draw(a["brow_density"], rng), 0.0, 1.0))
    return {"skin_tone": _rgb(tone), "skin_roughness": rough, "iris_color": _rgb(iris), "teeth_color": _rgb(teeth),
            "brow_color": _rgb(brow), "brow_density": density}


def draw_camera(cfg: dict, rng: np.random.Generator) -> CameraDraw:
    c = cfg["camera"]
    yaw = float(draw(c["yaw_deg"], rng))
    pitch = float(draw(c["pitch_deg"], rng))
    roll = float(draw(c["roll_deg"], rng))
    focal = float(draw(c["focal_mm"], rng))
    frac = float(draw(c["face_fraction"], rng))
    dist = float(draw(c["distance_m"], rng)) if "distance_m" in c else None
    jit = (float(draw(c["jitter"], rng)), float(draw(c["jitter"], rng)))
    if focal <= 0 or (dist is not None and dist <= 0) or frac <= 0:
        raise ValueError(f"camera draws must be positive (focal {focal}, distance {dist}, face_fraction {frac})")
    return CameraDraw(yaw, pitch, roll, focal, float(c["sensor_mm"]), None if dist is not None else frac, dist, jit)


def _pick_hdri(rng: np.random.Generator, n: int) -> int:
    """The first draw of the lighting stream: which of ``n`` HDRIs lights the sample."""
    if n < 1:
        raise ValueError("no HDRIs to light with: enable lighting.builtin_hdris or give lighting.hdri_dirs")
    return int(rng.integers(n))


def hdri_choice(seed: int, index: int, n_hdris: int) -> int:
    """Index of the HDRI sample ``index`` draws, without drawing the rest (runs group samples by it)."""
    return _pick_hdri(sample_streams(seed, index)["lighting"], n_hdris)


def draw_lighting(cfg: dict, hdris, rng: np.random.Generator) -> dict:
    L = cfg["lighting"]
    hdri = hdris[_pick_hdri(rng, len(hdris))]
    rot = float(draw(L["hdri_rotation_deg"], rng))
    strength = float(draw(L["hdri_strength"], rng))
    n = int(draw(L["extra_lights"], rng))
    lights = []
    for _ in range(max(0, n)):
        t = float(draw(L["light_temperature_k"], rng))
        lights.append(LightDraw(
            azimuth_deg=float(draw(L["light_azimuth_deg"], rng)),
            elevation_deg=float(draw(L["light_elevation_deg"], rng)),
            distance_m=float(draw(L["light_distance_m"], rng)),
            power_w=float(draw(L["light_power_w"], rng)),
            size_m=float(draw(L["light_size_m"], rng)),
            temperature_k=t,
            color=blackbody_rgb(t),
        ))
    return {"hdri": str(hdri), "hdri_rotation_deg": rot, "hdri_strength": strength, "lights": tuple(lights)}


def draw_background(cfg: dict, rng: np.random.Generator) -> dict:
    B = cfg["background"]
    visible = rng.random() < B["hdri_visible_prob"]
    grey = float(draw(B["color"], rng))
    tint = rng.uniform(-B["color_tint"], B["color_tint"], 3)
    color = _rgb(grey + tint)
    kind = "transparent" if B["transparent"] else ("hdri" if visible else "color")
    return {"background": kind, "background_color": color}


def draw_sample(cfg: dict, seed: int, index: int, source, hdris) -> SampleDraw:
    """All random choices of sample ``index`` (see the module docstring)."""
    s = sample_streams(seed, index)
    codes = draw_codes(cfg, source, s["identity"], s["expression"])
    pose = draw_pose(cfg, s["pose"])
    look = draw_appearance(cfg, s["appearance"])
    cam = draw_camera(cfg, s["camera"])
    light = draw_lighting(cfg, hdris, s["lighting"])
    bg = draw_background(cfg, s["background"])
    render_seed = int(s["render"].integers(0, 2**31 - 1))
    return SampleDraw(index=int(index), seed=int(seed), pose=pose, camera=cam, render_seed=render_seed,
                      **codes, **look, **light, **bg)
