"""Core of the spherical-embedding registration: networks, closed-form derivatives, losses,
sampling, training (sphere -> ellipsoid with an analytic answer), storage and input errors."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

torch = pytest.importorskip("torch")
trimesh = pytest.importorskip("trimesh")

from sphear_core.errors import InputError, MeshError, ShapeError  # noqa: E402
from sphear_core.registration import fit_pair, fit_single  # noqa: E402
from sphear_core.registration.embedding import (  # noqa: E402
    PairEmbedding,
    SphereEmbedding,
    SurfaceEmbedding,
    per_code,
    select_rows,
    surface_normalization,
    truncated_normal_codes,
)
from sphear_core.registration.losses import lr_schedule, w_reg_schedule  # noqa: E402
from sphear_core.registration.sampling import (  # noqa: E402
    TorchSurfaceSampler,
    sample_sphere,
    sample_surface,
    vertex_normals,
)
from sphear_core.registration.siren import PAIRS, ResidualMLP, hessian_frobenius_sq  # noqa: E402
from sphear_core.registration.train import autograd_hessian_sq  # noqa: E402

pytestmark = pytest.mark.torch

ABC = np.array([1.3, 0.8, 1.1])  # ellipsoid semi-axes relative to the template sphere
RADIUS = 0.1  # metres: head-sized


def assert_close(actual, expected, *, atol, rtol=0.0, what=""):
    """allclose that reports the largest difference and where it occurred."""
    a, e = np.asarray(actual, np.float64), np.asarray(expected, np.float64)
    assert a.shape == e.shape, f"{what}: shape {a.shape} vs {e.shape}"
    diff = np.abs(a - e) - (atol + rtol * np.abs(e))
    if np.any(diff > 0):
        i = np.unravel_index(np.argmax(diff), diff.shape)
        raise AssertionError(f"{what}: max excess {diff[i]:.3g} at {i}: {a[i]!r} vs {e[i]!r} "
                             f"(max |diff| {np.abs(a - e).max():.3g})")


@pytest.fixture(autouse=True, scope="module")
def _one_thread():
    # CI has 2 cores shared with other test workers; oversubscribed OpenMP threads are much slower
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def icosphere(level: int, radius: float = RADIUS):
    m = trimesh.creation.icosphere(subdivisions=level, radius=radius)
    return np.asarray(m.vertices, np.float32), np.asarray(m.faces, np.int64)


def ellipsoid_pair(n_landmarks: int = 40, seed: int = 0):
    """Template: icosphere(3) of radius 0.1 m. Scan: a randomly rotated icosphere(4) scaled to the
    ellipsoid (a x, b y, c z): another tessellation of a known surface. Landmarks p <-> ABC * p."""
    rng = np.random.default_rng(seed)
    tV, tF = icosphere(3)
    sV, sF = icosphere(4, 1.0)
    R = trimesh.transformations.random_rotation_matrix(rng.random(3))[:3, :3]
    sV = ((sV @ R.T) * RADIUS * ABC).astype(np.float32)
    p = rng.standard_normal((n_landmarks, 3))
    p = RADIUS * p / np.linalg.norm(p, axis=1, keepdims=True)
    return tV, tF, sV, sF, p.astype(np.float32), (p * ABC).astype(np.float32)


# --------------------------------------------------------------------------------------------
# closed-form derivatives
# --------------------------------------------------------------------------------------------
@pytest.mark.parametrize("arch", ["siren", "relu", "relu_rff"])
@pytest.mark.parametrize("modulation", ["hidden", "output"])
def test_closed_form_derivatives_match_torch_func(arch, modulation):
    from torch.func import hessian, jacrev

    module = SphereEmbedding(modulated=True, arch=arch, modulation=modulation, omega0=20.0,
                             generator=torch.Generator().manual_seed(3)).double()
    gen = torch.Generator().manual_seed(4)
    codes = torch.randn((2, 3), generator=gen, dtype=torch.float64)
    y = torch.randn((2, 5, 3), generator=gen, dtype=torch.float64)  # 5 points per code, off-sphere too
    T = module.decode_derivatives(y, mod=per_code(module.decoder_modulation(codes)))  # (2, 5, 10, 3)
    T1 = module.decode_derivatives(y, mod=per_code(module.decoder_modulation(codes)), order=1)
    assert T.shape == (2, 5, 10, 3) and T1.shape == (2, 5, 4, 3)
    assert_close(T1.detach(), T[..., :4, :].detach(), atol=1e-14, what="order 1 vs order 2")
    for k in range(2):
        mod = module.decoder_modulation(codes[k])
        for n in range(5):
            def S(p, mod=mod):
                return module.S_d(p, mod)
            J = jacrev(S)(y[k, n])  # (out, in)
            H = hessian(S)(y[k, n])  # (out, in, in)
            assert_close(T[k, n, 0].detach(), S(y[k, n]).detach(), atol=1e-13, what="value")
            assert_close(T[k, n, 1:4].T.detach(), J.detach(), atol=1e-12, what=f"{arch} Jacobian")
            Hc = torch.stack([T[k, n, 4 + p] for p in range(6)])  # (6, out)
            Hr = torch.stack([H[:, i, j] for i, j in PAIRS])
            assert_close(Hc.detach(), Hr.detach(), atol=1e-11, rtol=1e-10, what=f"{arch} Hessian")
            if arch != "relu":
                assert float(Hr.detach().abs().max()) > 1e-4  # a non-trivial Hessian was compared


def test_hessian_loss_and_its_gradient_match_autograd():
    module = SphereEmbedding(generator=torch.Generator().manual_seed(0)).double()
    gen = torch.Generator().manual_seed(1)
    codes = torch.randn((2, 3), generator=gen, dtype=torch.float64)
    y = torch.randn((2, 16, 3), generator=gen, dtype=torch.float64)
    y = y / y.norm(dim=-1, keepdim=True)
    closed = module.decoder_hessian_sq(y, mod=per_code(module.decoder_modulation(codes))).mean()
    index = torch.arange(2).repeat_interleave(16)
    ref = autograd_hessian_sq(module, y.reshape(-1, 3), select_rows(module.decoder_modulation(codes), index)).mean()
    assert_close(closed.detach(), ref.detach(), atol=0, rtol=1e-12, what="L_reg")
    params = [p for p in module.parameters()]
    g_closed = torch.autograd.grad(closed, params, allow_unused=True)
    g_ref = torch.autograd.grad(ref, params, allow_unused=True)
    n_used = 0
    for a, b in zip(g_closed, g_ref, strict=True):
        if b is None:
            assert a is None or float(a.abs().max()) == 0.0
            continue
        n_used += 1
        assert_close(a, b, atol=1e-12, rtol=1e-9, what="dL_reg/dparam")
    assert n_used > 10  # decoder and its modulator both receive gradients


def test_hessian_frobenius_counts_offdiagonal_twice():
    T = torch.zeros((1, 10, 3))
    T[0, 4, 0] = 1.0  # d2/dx0dx0 of output 0
    T[0, 7, 2] = 2.0  # d2/dx0dx1 of output 2: appears at (0,1) and (1,0)
    assert float(hessian_frobenius_sq(T)) == pytest.approx(1.0 + 2 * 4.0)
    with pytest.raises(ShapeError):
        hessian_frobenius_sq(torch.zeros((4, 9, 3)))


# --------------------------------------------------------------------------------------------
# networks
# --------------------------------------------------------------------------------------------
def test_siren_init_keeps_activations_uniform_through_depth():
    net = ResidualMLP(arch="siren", omega0=30.0, generator=torch.Generator().manual_seed(0))
    x = torch.rand((8192, 3), generator=torch.Generator().manual_seed(1)) * 2 - 1
    h = x
    with torch.no_grad():
        for i, lin in enumerate(net.layers):
            u = net._omega(i) * lin(h)
            h = torch.sin(u)
            # Sitzmann et al.: omega0 * W h has variance 1 (weights) plus ~2.3 from the default
            # bias init scaled by omega0, the same at every depth; the activations stay
            # arcsine-distributed on [-1, 1]: mean 0, std 1/sqrt(2)
            if i > 0:
                assert 1.5 < float(u.std()) < 2.2, (i, float(u.std()))
            assert abs(float(h.mean())) < 0.05, (i, float(h.mean()))
            assert 0.6 < float(h.std()) < 0.8, (i, float(h.std()))
            hist = torch.histc(h, bins=10, min=-1, max=1) / h.numel()
            assert float(hist.min()) > 0.04, (i, hist)  # no collapse onto a few values
        out = net(x)
    assert float(out.abs().max()) < 0.05  # the residual starts near zero


def test_parameter_counts_match_the_paper():
    from sphear_core.registration.siren import n_parameters

    module = SphereEmbedding()
    assert 66_000 <= n_parameters(module.S_e) <= 67_500  # "~66k"
    assert n_parameters(module.S_e_m) == 68_096  # "~68k": Mehta-style modulator, 5 x 128 tanh


def test_bad_network_options_raise():
    with pytest.raises(InputError):
        ResidualMLP(arch="tanh")
    with pytest.raises(InputError):
        SphereEmbedding(modulation="film")
    with pytest.raises(ShapeError):
        ResidualMLP()(torch.zeros((4, 2)))


def test_truncated_normal_codes_are_seeded_and_bounded():
    a = truncated_normal_codes(1000, 3, generator=torch.Generator().manual_seed(5))
    b = truncated_normal_codes(1000, 3, generator=torch.Generator().manual_seed(5))
    assert torch.equal(a, b) and a.dtype == torch.float32
    assert float(a.abs().max()) <= 2.0
    assert abs(float(a.mean())) < 0.1 and 0.8 < float(a.std()) < 0.95  # truncated N(0,1) std 0.88


# --------------------------------------------------------------------------------------------
# losses, schedules
# --------------------------------------------------------------------------------------------
def test_w_reg_schedule_is_log_linear_from_1e_1_to_1e_7():
    T = 10001
    assert w_reg_schedule(0, T) == pytest.approx(1e-1)
    assert w_reg_schedule(T - 1, T) == pytest.approx(1e-7)
    assert w_reg_schedule(T // 2, T) == pytest.approx(1e-4)
    w = [w_reg_schedule(s, T) for s in range(0, T, 500)]
    assert all(a > b for a, b in zip(w, w[1:], strict=False))
    steps = np.log10(w)
    assert_close(np.diff(steps), np.full(len(steps) - 1, steps[1] - steps[0]), atol=1e-9, what="log steps")
    with pytest.raises(InputError):
        w_reg_schedule(T, T)


def test_lr_schedule_decays_to_the_final_fraction():
    assert lr_schedule(0, 100, 1e-3) == pytest.approx(1e-3)
    assert lr_schedule(99, 100, 1e-3, final_fraction=0.05) == pytest.approx(5e-5)


# --------------------------------------------------------------------------------------------
# sampling
# --------------------------------------------------------------------------------------------
def two_triangles():
    V = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [3, 0, 0], [0, 3, 0]], np.float32)
    F = np.array([[0, 1, 2], [0, 3, 4]])  # areas 0.5 and 4.5
    return V, F


def test_numpy_surface_sampling_is_area_weighted_and_on_the_faces():
    V, F = two_triangles()
    s = sample_surface(V, F, 20000, np.random.default_rng(0))
    assert s.points.shape == (20000, 3) and s.face.shape == (20000,) and s.bary.shape == (20000, 3)
    assert abs((s.face == 0).mean() - 0.1) < 0.01
    assert np.all(s.bary >= 0) and np.allclose(s.bary.sum(1), 1, atol=1e-6)
    assert_close(s.points, (s.bary[:, :, None] * V[F[s.face]]).sum(1), atol=1e-5, what="bary -> points")
    again = sample_surface(V, F, 20000, np.random.default_rng(0))
    assert np.array_equal(s.points, again.points)
    # uniform within a face: the mean of samples on face 1 is its centroid
    assert_close(s.points[s.face == 1].mean(0), V[F[1]].mean(0), atol=0.03, what="centroid")


def test_torch_surface_sampling_matches_the_numpy_contract():
    V, F = two_triangles()
    sampler = TorchSurfaceSampler(torch.as_tensor(V), torch.as_tensor(F))
    s = sampler.sample(20000, torch.Generator().manual_seed(0))
    assert abs(float((s.face == 0).double().mean()) - 0.1) < 0.01
    pts = (s.bary.unsqueeze(-1) * torch.as_tensor(V)[torch.as_tensor(F)[s.face]]).sum(1)
    assert_close(s.points, pts, atol=1e-5, what="bary -> points")
    s2 = sampler.sample(20000, torch.Generator().manual_seed(0))
    assert torch.equal(s.points, s2.points)


def test_weighted_surface_sampling_follows_area_times_weight():
    V, F = two_triangles()  # face 0 holds 10 % of the area
    sampler = TorchSurfaceSampler(torch.as_tensor(V), torch.as_tensor(F))
    gen = torch.Generator().manual_seed(0)
    # no weights yet: weighted samples are area-uniform
    assert abs(float((sampler.sample(20000, gen, weighted=True).face == 0).double().mean()) - 0.1) < 0.01
    sampler.set_face_weights(torch.tensor([9.0, 1.0]))  # mass 0.9 : 0.9
    assert abs(float((sampler.sample(20000, gen, weighted=True).face == 0).double().mean()) - 0.5) < 0.015
    assert abs(float((sampler.sample(20000, gen).face == 0).double().mean()) - 0.1) < 0.01  # uniform unchanged
    with pytest.raises(ShapeError, match="face weights"):
        sampler.set_face_weights(torch.ones(3))
    with pytest.raises(InputError, match="finite"):
        sampler.set_face_weights(torch.tensor([1.0, float("nan")]))


def test_sphere_samples_are_unit_and_uniform():
    y = sample_sphere(50000, np.random.default_rng(0))
    assert_close(np.linalg.norm(y, axis=1), np.ones(len(y)), atol=1e-6, what="norm")
    assert_close(y.mean(0), np.zeros(3), atol=0.02, what="mean")
    assert_close((y * y).mean(0), np.full(3, 1 / 3), atol=0.01, what="second moment")


def test_vertex_normals_of_an_icosahedron_are_its_positions():
    V, F = icosphere(0, 1.0)  # by symmetry, exact for the icosahedron
    assert_close(vertex_normals(V, F), V / np.linalg.norm(V, axis=1, keepdims=True), atol=1e-6, what="normals")
    n, used = vertex_normals(np.vstack([V, [[5, 5, 5]]]), F, return_used=True)
    assert used[:-1].all() and not used[-1]


def test_surface_normalization_is_tessellation_invariant():
    V, F = icosphere(2)
    n0 = surface_normalization(V, F)
    V2, F2 = trimesh.remesh.subdivide(V, F)
    n1 = surface_normalization(V2, F2)
    assert_close(n0.centre, np.zeros(3), atol=1e-6, what="centre")
    assert n0.scale == pytest.approx(RADIUS, rel=0.02)  # a faceted sphere lies slightly inside
    assert n1.scale == pytest.approx(n0.scale, rel=1e-6)


# --------------------------------------------------------------------------------------------
# training: sphere -> ellipsoid with an analytic correspondence
# --------------------------------------------------------------------------------------------
ELLIPSOID_FIT = dict(steps=300, lr=1e-4, seed=0, omega0=5.0)


@pytest.fixture(scope="module")
def ellipsoid_embedding():
    data = ellipsoid_pair()
    return data, fit_pair(*data, **ELLIPSOID_FIT)


def radial_correspondence(tV):
    d = tV / np.linalg.norm(tV, axis=1, keepdims=True)
    return RADIUS * d / np.sqrt(((d / ABC) ** 2).sum(1, keepdims=True))


@pytest.mark.slow
def test_sphere_to_ellipsoid_registration_finds_the_analytic_correspondence(ellipsoid_embedding):
    (tV, tF, sV, sF, tL, sL), emb = ellipsoid_embedding
    truth = tV * ABC
    err = np.linalg.norm(emb.register(tV) - truth, axis=1) * 1000  # mm
    # the radial (closest-direction) correspondence that an embedding without working landmark
    # alignment falls back to is ~15 mm off on this ellipsoid; the method gets ~2 mm in 300 steps
    naive = np.linalg.norm(radial_correspondence(tV) - truth, axis=1).mean() * 1000
    assert naive > 12.0
    assert err.mean() < 3.5, f"mean registration error {err.mean():.2f} mm (radial baseline {naive:.1f} mm)"
    # registered points lie on the scan surface: the ellipsoid equation holds
    R = emb.register(tV)
    level = np.sqrt(((R / (RADIUS * ABC)) ** 2).sum(1))
    assert np.abs(level - 1).mean() < 0.01
    # both self-reconstructions are sub-millimetre
    assert np.linalg.norm(emb.reconstruct(sV, "scan") - sV, axis=1).mean() < 0.5e-3
    assert np.linalg.norm(emb.reconstruct(tV, "template") - tV, axis=1).mean() < 0.5e-3
    # landmarks agree in sphere space
    q = np.linalg.norm(emb.encode(tL, "template") - emb.encode(sL, "scan"), axis=1)
    assert q.mean() < 0.01
    assert np.allclose(np.linalg.norm(emb.encode(tV, "template"), axis=1), 1.0, atol=1e-5)


@pytest.mark.slow
def test_registration_is_tessellation_invariant(ellipsoid_embedding):
    (tV, tF, *_), emb = ellipsoid_embedding
    R = emb.register(tV)
    V2, F2 = trimesh.remesh.subdivide(tV, tF)  # old vertices first, then one per edge midpoint
    R2 = emb.register(V2)  # the same trained embedding: no retraining
    assert_close(R2[: len(tV)], R, atol=1e-6, what="original vertices")
    edges = np.unique(np.sort(np.concatenate([tF[:, [0, 1]], tF[:, [1, 2]], tF[:, [2, 0]]]), axis=1), axis=0)
    mid = 0.5 * (tV[edges[:, 0]] + tV[edges[:, 1]])
    # match each new vertex to its edge (subdivide's own ordering is an implementation detail)
    order = np.argsort(np.lexsort(mid.T))
    new = V2[len(tV):]
    new_sorted = new[np.lexsort(new.T)]
    assert_close(new_sorted, mid[np.lexsort(mid.T)], atol=1e-7, what="midpoints")
    R_new = R2[len(tV):][np.lexsort(new.T)]
    interp = (0.5 * (R[edges[:, 0]] + R[edges[:, 1]]))[np.lexsort(mid.T)]
    edge_len = np.linalg.norm(R[edges[:, 0]] - R[edges[:, 1]], axis=1)[np.lexsort(mid.T)]
    dev = np.linalg.norm(R_new - interp, axis=1)
    assert np.all(dev < 0.1 * edge_len), f"worst deviation {np.max(dev / edge_len):.3f} edge lengths"
    del order


@pytest.mark.slow
def test_arrays_and_model_file_round_trip_give_identical_outputs(ellipsoid_embedding, tmp_path):
    (tV, *_), emb = ellipsoid_embedding
    arrays = emb.to_arrays()
    assert all(isinstance(a, np.ndarray) and a.dtype != object for a in arrays.values())
    again = PairEmbedding.from_arrays(arrays)
    assert np.array_equal(again.register(tV), emb.register(tV))
    path = emb.save(tmp_path / "reg.npz")
    loaded = PairEmbedding.load(path)
    assert np.array_equal(loaded.register(tV), emb.register(tV))
    assert np.array_equal(loaded.code_scan, emb.code_scan)
    with pytest.raises(Exception, match="surface"):
        SurfaceEmbedding.from_arrays(arrays)  # a pair file is not a single-surface embedding


def test_register_accepts_torch_and_stays_differentiable():
    data = ellipsoid_pair()
    emb = fit_pair(*data, steps=2, seed=0)
    x = torch.as_tensor(data[0][:10]).requires_grad_(True)
    out = emb.register(x)
    assert isinstance(out, torch.Tensor) and out.shape == (10, 3)
    out.sum().backward()
    assert x.grad is not None and torch.isfinite(x.grad).all()


def test_training_is_reproducible_under_a_seed():
    data = ellipsoid_pair()
    a = fit_pair(*data, steps=4, seed=7, n_surface=64, n_sphere=32).to_arrays()
    b = fit_pair(*data, steps=4, seed=7, n_surface=64, n_sphere=32).to_arrays()
    c = fit_pair(*data, steps=4, seed=8, n_surface=64, n_sphere=32).to_arrays()
    assert a.keys() == b.keys()
    assert all(np.array_equal(a[k], b[k]) for k in a)
    assert not all(np.array_equal(a[k], c[k]) for k in a if k.startswith("w."))


def test_fit_single_reconstructs_and_reports_errors():
    V, F = icosphere(3)
    V = (V * np.array([1.0, 1.2, 0.9])).astype(np.float32)
    emb = fit_single(V, F, steps=60, lr=3e-4, seed=0, omega0=5.0, n_surface=256, n_sphere=64)
    before = fit_single(V, F, steps=1, seed=0, omega0=5.0).reconstruction_error_mm(V)
    err = emb.reconstruction_error_mm(V)
    assert err < 0.5 * before, (err, before)
    assert 0.0 <= emb.normal_error_deg(V, F) < 10.0
    again = SurfaceEmbedding.from_arrays(emb.to_arrays())
    assert np.array_equal(again.reconstruct(V), emb.reconstruct(V))


def test_error_driven_sampling_draws_where_the_error_is_and_is_reproducible():
    """adaptive_sampling: part of each step's samples follow a running per-face error estimate."""
    from sphear_core.registration.train import FaceErrorSampler

    V, F = icosphere(2)
    sampler = TorchSurfaceSampler(torch.as_tensor(V, dtype=torch.float32), torch.as_tensor(F))
    fe = FaceErrorSampler(sampler, 0.5, every=10)
    gen = torch.Generator().manual_seed(0)
    c = V[F].mean(1)[:, 1]
    hard = torch.as_tensor(c > 0.7 * c.max())  # a cap of faces with 10x the error
    for step in range(60):
        X, face, n_uniform = fe.sample(200, gen, step)
        assert X.shape == (200, 3) and face.shape == (200,) and n_uniform == 100
        fe.update(face, torch.where(hard[face], 1.0, 0.1))
    assert float(fe.face_err[hard].mean()) > 3 * float(fe.face_err[~hard].mean())
    _, face, n_uniform = fe.sample(4000, gen, 60)  # step 60 rebuilds the weighted CDF
    share_area = float(sampler.area[hard].sum() / sampler.area.sum())
    share_uniform = float(hard[face[:n_uniform]].double().mean())
    share_weighted = float(hard[face[n_uniform:]].double().mean())
    assert abs(share_uniform - share_area) < 0.03
    assert share_weighted > 2.5 * share_area, (share_weighted, share_area)
    assert FaceErrorSampler(sampler, 0.999, every=10).sample(512, gen, 0)[2] == 1  # never no uniform sample
    # in training: reproducible under the seed, and not the paper's sampling
    V2 = (V * np.array([1.0, 1.2, 0.9])).astype(np.float32)
    a = fit_single(V2, F, steps=30, n_surface=128, n_sphere=32, adaptive_sampling=0.5, adaptive_every=10).to_arrays()
    b = fit_single(V2, F, steps=30, n_surface=128, n_sphere=32, adaptive_sampling=0.5, adaptive_every=10).to_arrays()
    c = fit_single(V2, F, steps=30, n_surface=128, n_sphere=32).to_arrays()
    assert all(np.array_equal(a[k], b[k]) for k in a)
    assert not all(np.array_equal(a[k], c[k]) for k in a if k.startswith("w."))
    data = ellipsoid_pair()  # the pair trainer samples both surfaces so
    a, b, c = (fit_pair(*data, steps=12, n_surface=64, n_sphere=16, adaptive_every=4, **o).to_arrays()
               for o in (dict(adaptive_sampling=0.5), dict(adaptive_sampling=0.5), {}))
    assert all(np.array_equal(a[k], b[k]) for k in a)
    assert not all(np.array_equal(a[k], c[k]) for k in a if k.startswith("w."))
    for bad in (1.0, -0.1):
        with pytest.raises(InputError, match="adaptive_sampling"):
            fit_single(V2, F, steps=2, adaptive_sampling=bad)


def test_training_variants_run():
    data = ellipsoid_pair()
    calls = []
    for opts in (dict(hessian="autograd"), dict(hessian_every=2), dict(arch="relu_rff"), dict(arch="relu"),
                 dict(modulation="output")):
        emb = fit_pair(*data, steps=2, n_surface=32, n_sphere=8, progress_callback=lambda *a: calls.append(a),
                       callback_every=1, **opts)
        assert np.isfinite(emb.register(data[0][:5])).all()
    step, total, losses = calls[-1]
    assert total == 2 and {"rec", "lmks", "reg", "w_reg"} <= set(losses)


def _deformation_hessian_sq(emb, n=512):
    """mean ||H_D||_F^2 of D(y) = g(y, c_s) - g(y, c_t) at n sphere points."""
    from sphear_core.registration.embedding import per_code
    from sphear_core.registration.siren import hessian_frobenius_sq

    y = torch.randn((n, 3), generator=torch.Generator().manual_seed(9))
    y = (y / y.norm(dim=1, keepdim=True)).expand(2, n, 3)
    codes = torch.as_tensor(np.stack([emb.code_template, emb.code_scan]))
    with torch.no_grad():
        T = emb.module.decode_derivatives(y, mod=per_code(emb.module.decoder_modulation(codes)))
    return float(hessian_frobenius_sq(T[1] - T[0]).mean())


def test_deformation_term_smooths_the_template_to_scan_map():
    """w_def penalises the Hessian of D(y) = g(y, c_s) - g(y, c_t): zero for equal codes, and
    training with it ends with a smoother deformation than training without."""
    from sphear_core.registration.train import PairTrainer, TrainConfig

    data = ellipsoid_pair(n_landmarks=12)
    cfg = TrainConfig(steps=40, n_surface=128, n_sphere=64, omega0=10.0, w_def=1.0, seed=0)
    tr = PairTrainer(*data, cfg)
    tr.codes = tr.codes[[0, 0]]  # same code on both sides: no deformation
    assert tr.step(return_losses=True)["def"] == pytest.approx(0.0, abs=1e-12)
    runs = {w: fit_pair(*data, steps=40, n_surface=128, n_sphere=64, omega0=10.0, w_def=w, seed=0) for w in (0.0, 1.0)}
    smooth, free = _deformation_hessian_sq(runs[1.0]), _deformation_hessian_sq(runs[0.0])
    assert smooth < 0.7 * free, (smooth, free)
    emb = fit_pair(*data, steps=4, n_surface=32, n_sphere=8, w_def=1.0, hessian_every=2)
    assert np.isfinite(emb.register(data[0][:5])).all()
    with pytest.raises(InputError, match="w_def"):
        fit_pair(*data, steps=1, w_def=-1.0)
    with pytest.raises(InputError, match="closed"):
        fit_pair(*data, steps=1, w_def=1.0, hessian="autograd")


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_cuda_training_runs():
    data = ellipsoid_pair()
    emb = fit_pair(*data, steps=3, device="cuda", seed=0)
    assert np.isfinite(emb.register(data[0])).all()


# --------------------------------------------------------------------------------------------
# input errors
# --------------------------------------------------------------------------------------------
def test_bad_inputs_raise_specific_errors():
    tV, tF, sV, sF, tL, sL = ellipsoid_pair(n_landmarks=10)
    fit = lambda *a, **k: fit_pair(*a, steps=1, **k)  # noqa: E731
    with pytest.raises(ShapeError, match="template"):
        fit(tV[:, :2], tF, sV, sF, tL, sL)
    bad = sV.copy()
    bad[3, 1] = np.nan
    with pytest.raises(MeshError, match="NaN"):
        fit(tV, tF, bad, sF, tL, sL)
    with pytest.raises(MeshError, match="no faces"):
        fit(tV, np.zeros((0, 3), np.int64), sV, sF, tL, sL)
    with pytest.raises(InputError, match="landmarks"):
        fit(tV, tF, sV, sF, tL[:2], sL[:2])
    with pytest.raises(ShapeError, match="same shape"):
        fit(tV, tF, sV, sF, tL, sL[:9])
    with pytest.raises(ShapeError):
        fit(tV, tF, sV, sF, tL[:, :2], sL[:, :2])
    with pytest.raises(InputError, match="indices"):
        fit(tV, tF + len(tV), sV, sF, tL, sL)
    with pytest.raises(InputError, match="unknown training options"):
        fit(tV, tF, sV, sF, tL, sL, w_lmk=1.0)
    with pytest.raises(InputError, match="arch"):
        fit(tV, tF, sV, sF, tL, sL, arch="mlp")
    with pytest.raises(InputError):
        fit(tV, tF, sV, sF, tL, sL, seed=-1)
    emb = fit(tV, tF, sV, sF, tL, sL)
    with pytest.raises(ShapeError):
        emb.register(np.zeros((4, 2)))
    with pytest.raises(InputError, match="NaN"):
        emb.register(np.full((4, 3), np.nan))
    with pytest.raises(InputError, match="surface"):
        emb.encode(tV, "target")
    with pytest.raises(MeshError, match="NaN"):
        fit_single(bad, sF, steps=1)


def test_registration_package_imports_without_torch_until_needed():
    code = ("import sys; import sphear_core, sphear_core.registration; "
            "assert 'torch' not in sys.modules, 'torch imported eagerly'; "
            "from sphear_core.registration.sampling import sample_surface; "
            "assert 'torch' not in sys.modules")
    subprocess.run([sys.executable, "-c", code], check=True)


@pytest.mark.parametrize("kick", [0.02, 0.5])  # the loss jumps; the loss turns NaN
def test_a_collapsed_embedding_training_is_restored_and_slowed(kick):
    """The divergence guard: weights wrecked mid-run (as a Siren collapse leaves them) come back
    from the best window, the learning rate halves, and the restart is recorded."""
    import torch

    from sphear_core.registration.train import GUARD_WINDOW, SurfaceTrainer, _config

    V, F = icosphere(3)
    tr = SurfaceTrainer(V, F, _config(steps=4 * GUARD_WINDOW, seed=0))
    before = {}

    def wreck(step, steps, losses):
        if step > 2 * GUARD_WINDOW + 40 and not before:
            before["rec"] = tr.result().reconstruction_error_mm(V)
            tr.module.train()
            with torch.no_grad():
                for p in tr.module.parameters():
                    p.add_(kick * torch.randn(p.shape, generator=torch.Generator().manual_seed(1)))

    tr.run(wreck, callback_every=50)
    emb = tr.result()
    assert len(tr.restarts) == 1 and tr.restarts[0]["step"] == 3 * GUARD_WINDOW, tr.restarts
    assert tr.lr_scale == 0.5 and emb.info["restarts"] == tr.restarts
    assert emb.reconstruction_error_mm(V) < 1.5 * before["rec"]
