"""The dataset generator end to end with the bpy module: labels against geometry, alignment with
the render, determinism of one sample across runs, kill-and-resume, EEVEE headless, Ray fan-out.

Tiny renders (64-96 px, few samples) keep this file at about a minute or two on 2 cores.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("bpy")
pytestmark = pytest.mark.blender

REPO = Path(__file__).resolve().parents[1]
SCRIPT = REPO / "generators" / "make_dataset.py"
RES = 96
COMMON = ["--resolution", str(RES), "--samples", "8", "--seed", "5", "--device", "cpu", "--no-progress"]


def _env(tmp_path: Path) -> dict:
    env = dict(os.environ)
    env.setdefault("BLENDER_USER_RESOURCES", str(tmp_path / "blender-user"))
    return env


def _read_sample(out: Path, i: int) -> dict:
    from generators import outputs as O

    return json.loads(O.sample_paths(out, i)["labels"].read_text())


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    """Samples 36..38 (Cycles, denoised), rendered once per session even with pytest-xdist: the first
    worker renders them under a file lock in the session's shared temp folder, the others reuse them."""
    import fcntl

    from generators import make_dataset as M

    shared = tmp_path_factory.getbasetemp()
    if os.environ.get("PYTEST_XDIST_WORKER"):
        shared = shared.parent  # common to all workers of this session
    out = shared / "generator-dataset"
    with open(shared / "generator-dataset.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        args = M.parse_args(["--start", "36", "--count", "3", "--out", str(out), *COMMON])
        summary, run = M.generate(args)
    assert not summary["failed"] and summary["rendered"] + summary["skipped"] == 3, summary
    return out, run, summary


# ---------------------------------------------------------------------------- files and formats
def test_layout_manifest_and_file_formats(dataset):
    OpenEXR = pytest.importorskip("OpenEXR")
    from generators import outputs as O
    from sphear_core.io.png import read_png

    out, run, _ = dataset
    m = json.loads((out / "manifest.json").read_text())
    assert m["format"] == O.FORMAT and m["seed"] == 5 and m["config"]["render"]["resolution"] == RES
    assert m["models"]["geometry"]["installed"] == run.source.has_geometry
    if not run.source.has_geometry:
        assert "not installed" in m["models"]["geometry"]["note"]
    assert m["models"]["hair"]["installed"] is False and len(m["hdris"]) >= 8
    assert [c["name"] for c in m["classes"]][:3] == ["background", "skin", "lips"]
    assert m["versions"]["blender"] and m["template_hash"] == run.template.hash
    for i in (36, 37, 38):
        p = O.sample_paths(out, i)
        d = _read_sample(out, i)
        assert set(d["files"]) == {"rgb", "segmentation", "depth", "normals", "coords"}
        rgb = read_png(p["rgb"])
        assert rgb.shape == (RES, RES, 3) and rgb.std() > 5
        seg = read_png(p["segmentation"])[..., 0]
        assert seg.shape == (RES, RES) and seg.max() <= 12 and (seg == 0).any() and (seg == 1).any()
        with OpenEXR.File(str(p["depth"])) as f:
            z = f.channels()["Z"].pixels
        assert z.dtype == np.float32 and z.shape == (RES, RES)
        np.testing.assert_array_equal(z > 0, seg > 0)
        with OpenEXR.File(str(p["normals"])) as f:
            ch = f.channels()
            n = ch["RGB"].pixels if "RGB" in ch else np.stack([ch[k].pixels for k in "RGB"], -1)
        np.testing.assert_allclose(np.linalg.norm(n[seg > 0], axis=-1), 1.0, atol=1e-4)
        with OpenEXR.File(str(p["coords"])) as f:
            ch = f.channels()
            c = ch["RGBA"].pixels if "RGBA" in ch else np.stack([ch[k].pixels for k in "RGBA"], -1)
        np.testing.assert_array_equal(c[..., 3] > 0, seg > 0)
        # depth at visible in-image landmarks is their camera z (pixel-centre sampling: most of them)
        lm = d["landmarks"]["478"]
        px = np.asarray(lm["image_px"])
        ok = np.asarray(lm["visible"]) & np.asarray(lm["in_image"])
        ij = np.floor(px[ok]).astype(int)
        dz = np.abs(z[ij[:, 1], ij[:, 0]] - np.asarray(lm["camera_m"])[ok, 2])
        assert np.median(dz) < 0.002
    assert not list(out.rglob(".*.tmp-*"))


# ---------------------------------------------------------------------------- labels vs geometry
def test_landmarks_project_with_the_stored_camera(dataset, template):
    from generators.labels import face_frame, pose_head
    from sphear_core.render import Camera

    out, run, _ = dataset
    for i in (36, 37, 38):
        d = _read_sample(out, i)
        cam = Camera.from_dict(d["camera"])
        for which in ("478", "68"):
            lm = d["landmarks"][which]
            X = np.asarray(lm["camera_m"])
            h = X @ cam.K.T
            np.testing.assert_allclose(h[:, :2] / h[:, 2:], lm["image_px"], atol=1e-6)
        # and the model's world landmarks, re-derived from the stored draw, project onto them too
        from blender_addon.posing import PoseControls

        pose = PoseControls(**d["draw"]["pose"])
        rest = run.source.rest(np.asarray(d["draw"]["shape"], np.float32), np.asarray(d["draw"]["expression"], np.float32))
        posed = pose_head(template, rest.vertices, rest.joints, pose, d["draw"]["preset_pose"])
        px, _ = cam.project(template.landmark_points(posed.vertices, "478"))
        np.testing.assert_allclose(px, d["landmarks"]["478"]["image_px"], atol=1e-6)
        centre, _ = face_frame(template, posed, rest.vertices)
        np.testing.assert_allclose(centre, d["camera"]["target_world"], atol=1e-9)


def test_mask_classes_under_visible_landmarks(dataset, template):
    from generators import outputs as O
    from generators.labels import CLASS_ID, PART_CLASS
    from sphear_core.io.png import read_png

    out, _, _ = dataset
    groups = template.landmark_groups
    mouth = {CLASS_ID[n] for n in ("lips", "teeth", "tongue", "mouth_interior")}
    own_part = np.asarray(template.part_names)[template.face_part[template.landmarks478[0]]]
    own_cls = np.array([CLASS_ID[PART_CLASS[p]] for p in own_part])
    agree, total = 0, 0
    for i in (36, 37, 38):
        d = _read_sample(out, i)
        seg = read_png(O.sample_paths(out, i)["segmentation"])[..., 0]
        lm = d["landmarks"]["478"]
        ok = np.asarray(lm["visible"]) & np.asarray(lm["in_image"])
        ij = np.floor(np.asarray(lm["image_px"])).astype(int)
        cls = np.where(ok, seg[np.clip(ij[:, 1], 0, RES - 1), np.clip(ij[:, 0], 0, RES - 1)], -1)
        # lip landmarks on the lips (at 96 px a pixel is ~2 mm, so points near the lip border may see the
        # skin beside it; test_generator_core checks the same at 512 px, where nearly all hit the mouth)
        lips = [k for k in groups["lips"] if ok[k] and own_cls[k] == CLASS_ID["lips"]]
        assert lips and np.mean([cls[k] in mouth for k in lips]) >= 0.6, [cls[k] for k in lips]
        eye = {CLASS_ID[n] for n in ("iris", "sclera", "eyelashes", "skin")}  # iris rim points meet the lids
        rim = [k for g in ("left_iris", "right_iris") for k in groups[g] if ok[k]]
        if rim:  # none are visible when the lids are closed
            assert np.mean([cls[k] in eye for k in rim]) >= 0.8
        for centre in (468, 473):  # the iris centres are on the iris
            if ok[centre]:
                assert cls[centre] == CLASS_ID["iris"], (i, centre, cls[centre])
        brow_like = {CLASS_ID["skin"], CLASS_ID["eyebrows"]}
        brows = [k for g in ("left_eyebrow", "right_eyebrow") for k in groups[g] if ok[k]]
        assert np.mean([cls[k] in brow_like for k in brows]) >= 0.85
        # brows are where the template's eyebrow mask is: some brow landmarks fall on it
        assert any(cls[k] == CLASS_ID["eyebrows"] for k in brows)
        # overall: the pixel under a visible landmark has the class of the landmark's own triangle
        # (brows relabel skin), nearly always away from class boundaries
        from tests.test_generator_core import _uniform_3x3

        inner = ok & _uniform_3x3(seg, ij)
        expect = np.where(((own_cls == CLASS_ID["skin"]) & (cls == CLASS_ID["eyebrows"])) | (cls == CLASS_ID["eyelashes"]),
                          cls, own_cls)
        agree += int(np.sum((cls == expect) & inner))
        total += int(inner.sum())
    assert agree / total > 0.97, agree / total


def test_dense_map_holds_the_template_position(dataset, template):
    from generators import outputs as O
    from generators.exr import read_exr

    out, _, _ = dataset
    tpl_lm = template.landmark_points(template.vertices, "478")
    errs, foot = [], []
    for i in (36, 37, 38):
        d = _read_sample(out, i)
        c = read_exr(O.sample_paths(out, i)["coords"])
        xyz = np.stack([c["R"], c["G"], c["B"]], -1)
        lm = d["landmarks"]["478"]
        ok = np.asarray(lm["visible"]) & np.asarray(lm["in_image"])
        ij = np.floor(np.asarray(lm["image_px"])[ok]).astype(int)
        got = xyz[ij[:, 1], ij[:, 0]]
        covered = c["A"][ij[:, 1], ij[:, 0]] > 0
        errs.append(np.linalg.norm(got[covered] - tpl_lm[ok][covered], axis=1))
        # size of one pixel on the surface at the landmark depth
        foot.append(np.asarray(lm["camera_m"])[ok][covered, 2] / d["camera"]["K"][0][0])
    e, f = np.concatenate(errs), np.concatenate(foot)
    assert np.median(e / f) < 1.0, np.median(e / f)  # within a pixel's footprint (pixel centre vs landmark)
    assert np.percentile(e, 90) < 0.01


def test_render_silhouette_aligns_with_the_labels(tmp_path, template):
    """Transparent background: Blender's alpha and the label mask are the same silhouette; the live
    scene deforms like the NumPy LBS and its camera projects like the stored OpenCV one."""
    import bpy
    from bpy_extras.object_utils import world_to_camera_view
    from mathutils import Vector

    from blender_addon.bridge.arrays import to_blender_axes
    from blender_addon.posing import PoseControls
    from generators import make_dataset as M
    from generators import outputs as O
    from generators.labels import pose_head
    from sphear_core.io.png import read_png
    from sphear_core.render import Camera

    cfg = tmp_path / "transparent.toml"
    cfg.write_text("[background]\ntransparent = true\n")
    out = tmp_path / "data"
    args = M.parse_args(["--count", "2", "--out", str(out), "--config", str(cfg), "--resolution", "96",
                         "--samples", "4", "--no-denoise", "--device", "cpu", "--no-progress"])
    summary, run = M.generate(args)
    assert summary["rendered"] == 2
    # one scene, updated: one head mesh and rig, the world image set once per HDRI used
    assert sum(o.type == "MESH" for o in bpy.data.objects) == 1 and sum(o.type == "ARMATURE" for o in bpy.data.objects) == 1
    hdris = {_read_sample(out, i)["draw"]["hdri"] for i in range(2)}
    assert run.scene.world_changes == len(hdris)
    # the scene still holds the sample rendered last
    last = summary["samples"][-1]["index"]
    d = _read_sample(out, last)
    rest = run.source.rest(np.asarray(d["draw"]["shape"], np.float32), np.asarray(d["draw"]["expression"], np.float32))
    posed = pose_head(template, rest.vertices, rest.joints, PoseControls(**d["draw"]["pose"]), d["draw"]["preset_pose"])
    assert np.abs(run.scene.evaluated_vertices() - posed.vertices).max() < 1e-5
    cam = Camera.from_dict(d["camera"])
    pts = template.landmark_points(posed.vertices, "68")
    px, _ = cam.project(pts)
    content = run.scene.content  # the HDRI rotation turns head, camera and lights together
    world_pts = to_blender_axes(pts).astype(np.float64) @ content[:3, :3].T + content[:3, 3]
    for p, q in zip(world_pts, px, strict=True):
        v = world_to_camera_view(bpy.context.scene, run.scene.camera, Vector(p.tolist()))
        assert abs(v.x * 96 - q[0]) < 1e-3 and abs((1.0 - v.y) * 96 - q[1]) < 1e-3
    for i in range(2):
        p = O.sample_paths(out, i)
        rgba = read_png(p["rgb"])
        assert rgba.shape[2] == 4
        alpha = rgba[..., 3] > 127
        mask = read_png(p["segmentation"])[..., 0] > 0
        iou = (alpha & mask).sum() / (alpha | mask).sum()
        assert iou > 0.97, iou
        ya, xa = np.nonzero(alpha)
        ym, xm = np.nonzero(mask)
        assert abs(xa.mean() - xm.mean()) < 0.25 and abs(ya.mean() - ym.mean()) < 0.25


# ---------------------------------------------------------------------------- determinism, resume
def test_sample_37_alone_is_identical(dataset, tmp_path):
    """A fresh process rendering only sample 37 reproduces the in-sequence sample 37 byte for byte
    (Cycles CPU with a fixed seed is deterministic; persistent data does not change the result)."""
    from generators import outputs as O

    out, _, _ = dataset
    other = tmp_path / "alone"
    r = subprocess.run([sys.executable, str(SCRIPT), "--start", "37", "--count", "1", "--out", str(other), *COMMON],
                       capture_output=True, text=True, timeout=300, env=_env(tmp_path))
    assert r.returncode == 0, r.stderr[-3000:]
    a, b = O.sample_paths(out, 37), O.sample_paths(other, 37)
    for kind in ("labels", "segmentation", "depth", "normals", "coords", "rgb"):
        assert a[kind].read_bytes() == b[kind].read_bytes(), kind
    assert not O.sample_paths(other, 36)["labels"].exists()


def test_other_seed_into_the_same_folder_is_refused(dataset, tmp_path):
    out, _, _ = dataset
    r = subprocess.run([sys.executable, str(SCRIPT), "--count", "1", "--out", str(out), *COMMON[:-3], "--seed", "6"],
                       capture_output=True, text=True, timeout=300, env=_env(tmp_path))
    assert r.returncode != 0 and "another dataset" in r.stderr


def test_killed_run_resumes_to_a_complete_dataset(tmp_path):
    """SIGKILL a real run twice (inside its 3rd and its 5th sample), rerun the same command: every
    sample is there once, whole, and the ones finished before a kill were skipped, not redone."""
    from generators import outputs as O
    from generators.exr import read_exr
    from sphear_core.io.png import read_png

    out = tmp_path / "data"
    n = 6
    cmd = [sys.executable, str(SCRIPT), "--count", str(n), "--out", str(out), "--resolution", "64", "--samples", "2",
           "--no-denoise", "--device", "cpu", "--no-progress"]

    def run_and_kill(after: int) -> list[int]:
        proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=_env(tmp_path))
        t0 = time.time()
        while time.time() - t0 < 240 and proc.poll() is None:
            if len(list(out.glob("000/[0-9]*.json"))) >= after:
                break
            time.sleep(0.02)
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=30)
        return [i for i in range(n) if O.is_complete(out, i)]

    done_1 = run_and_kill(2)
    assert 2 <= len(done_1) < n, done_1
    mtimes = {i: O.sample_paths(out, i)["labels"].stat().st_mtime_ns for i in done_1}
    done_2 = run_and_kill(len(done_1) + 2)
    assert set(done_1) <= set(done_2) and len(done_2) < n, (done_1, done_2)
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=300, env=_env(tmp_path))
    assert r.returncode == 0, r.stderr[-3000:]
    assert f"{len(done_2)} already done" in r.stdout
    for i in range(n):
        assert O.is_complete(out, i)
        p = O.sample_paths(out, i)
        assert read_png(p["rgb"]).shape == (64, 64, 3)
        assert read_png(p["segmentation"]).shape[:2] == (64, 64)
        for k in ("depth", "normals", "coords"):
            assert next(iter(read_exr(p[k]).values())).shape == (64, 64)
        json.loads(p["labels"].read_text())
    for i, t in mtimes.items():  # finished samples were skipped, not redone
        assert O.sample_paths(out, i)["labels"].stat().st_mtime_ns == t
    files = sorted(f.name for f in (out / "000").iterdir())
    assert len(files) == n * 6 and not [f for f in files if ".tmp-" in f or f.endswith(".tga")], files


def test_coco_export_of_a_dataset(dataset, tmp_path):
    out, _, _ = dataset
    r = subprocess.run([sys.executable, str(SCRIPT), "--out", str(out), "--export-only", "--format", "coco"],
                       capture_output=True, text=True, timeout=120, env=_env(tmp_path))
    assert r.returncode == 0, r.stderr
    coco = json.loads((out / "coco_keypoints.json").read_text())
    assert [im["id"] for im in coco["images"]] == [36, 37, 38]
    d = _read_sample(out, 37)
    ann = next(a for a in coco["annotations"] if a["image_id"] == 37 and a["category_id"] == 1)
    kp = np.asarray(ann["keypoints"]).reshape(68, 3)
    lm = d["landmarks"]["68"]
    inside = np.asarray(lm["in_image"])
    np.testing.assert_allclose(kp[inside, :2], np.asarray(lm["image_px"])[inside])
    assert set(kp[:, 2].tolist()) <= {0, 1, 2}


# ---------------------------------------------------------------------------- EEVEE and Ray
def test_eevee_renders_headless(tmp_path):
    """EEVEE through EGL (Mesa llvmpipe here) renders aligned with the labels."""
    from generators import outputs as O
    from sphear_core.io.png import read_png

    cfg = tmp_path / "eevee.toml"
    cfg.write_text("[background]\ntransparent = true\n[render]\neevee_shadows = false\neevee_probe_resolution = \"128\"\n")
    out = tmp_path / "data"
    r = subprocess.run([sys.executable, str(SCRIPT), "--count", "1", "--out", str(out), "--engine", "eevee",
                        "--resolution", "64", "--samples", "1", "--config", str(cfg), "--no-progress"],
                       capture_output=True, text=True, timeout=400, env=_env(tmp_path))
    assert r.returncode == 0, r.stderr[-3000:]
    p = O.sample_paths(out, 0)
    rgba = read_png(p["rgb"])
    alpha = rgba[..., 3] > 127
    mask = read_png(p["segmentation"])[..., 0] > 0
    assert (alpha & mask).sum() / (alpha | mask).sum() > 0.95
    assert rgba[alpha][:, :3].std() > 3  # shaded, not flat
    assert json.loads((out / "manifest.json").read_text())["config"]["render"]["engine"] == "eevee"


@pytest.mark.slow
def test_ray_launcher_with_two_workers_retries_a_failed_worker(tmp_path):
    pytest.importorskip("ray")
    from generators import outputs as O

    out = tmp_path / "data"
    env = _env(tmp_path) | {"SPHEAR_GEN_FAULT_AFTER": "1", "RAY_USAGE_STATS_ENABLED": "0"}
    r = subprocess.run([sys.executable, str(REPO / "generators" / "launch_ray.py"), "--workers", "2", "--no-progress",
                        "--", "--count", "4", "--out", str(out), "--resolution", "64", "--samples", "2",
                        "--no-denoise", "--device", "cpu"],
                       capture_output=True, text=True, timeout=400, env=env)
    assert r.returncode == 0, (r.stdout[-2000:], r.stderr[-3000:])
    assert "4/4 samples complete" in r.stdout
    assert all(O.is_complete(out, i) for i in range(4))
    for k in range(2):  # each worker died once (fault injection) and was started again
        log = (out / "logs" / f"shard-{k}-of-2.log").read_text()
        assert log.count("=== ") == 2, log[-2000:]
        assert json.loads((out / "shards" / f"shard-{k}-of-2.json").read_text())["shard"] == [k, 2]
