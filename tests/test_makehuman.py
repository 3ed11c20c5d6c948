"""MakeHuman macro/detail blending on MakeHuman's topology, and its transfer onto the template."""

from __future__ import annotations

import numpy as np
import pytest

from sphear_core.errors import InputError
from sphear_core.geometry.makehuman import (
    AGE_ANCHORS,
    MacroParams,
    MakeHumanBlender,
    MakeHumanIdentity,
    age_weights,
    detail_modifiers,
    macro_target_weights,
    rigid_align,
)
from sphear_core.template.sources import MakeHumanHead


def test_age_weights_hit_the_anchors_and_interpolate():
    for name, years in AGE_ANCHORS:
        w = age_weights(years)
        assert w[name] == pytest.approx(1.0) and sum(w.values()) == pytest.approx(1.0)
    w = age_weights(18.0)  # halfway between child (11) and young (25)
    assert w["child"] == pytest.approx(0.5) and w["young"] == pytest.approx(0.5)
    for bad in (0.5, 91.0, float("nan")):
        with pytest.raises(InputError):
            age_weights(bad)


def test_macro_weights_follow_makehuman_semantics():
    p = MacroParams(gender=0.25, age=25.0, muscle=0.5, weight=0.5, african=0.2, asian=0.3, caucasian=0.5)
    w = macro_target_weights(p)
    ethnic = {k: v for k, v in w.items() if "universal" not in k}
    assert sum(ethnic.values()) == pytest.approx(1.0)
    assert w["macrodetails/asian-female-young"] == pytest.approx(0.3 * 0.75)
    assert not any("universal" in k for k in w)  # average muscle and weight is the base shape
    heavy = macro_target_weights(MacroParams(weight=1.0, muscle=0.5))
    uni = {k: v for k, v in heavy.items() if "universal" in k}
    assert set(uni) == {"macrodetails/universal-female-young-averagemuscle-maxweight",
                        "macrodetails/universal-male-young-averagemuscle-maxweight"}
    assert sum(uni.values()) == pytest.approx(1.0)


@pytest.mark.parametrize("kwargs", [{"gender": 1.5}, {"age": 0.0}, {"african": 0.5, "asian": 0.5, "caucasian": 0.5},
                                    {"weight": float("nan")}])
def test_macro_params_validate(kwargs):
    with pytest.raises(InputError):
        MacroParams(**kwargs)


def test_detail_modifiers_pair_opposites():
    names = ["macrodetails/x", "nose/nose-width1-decr", "nose/nose-width1-incr", "head/head-oval", "asym/asym-ear-1-l",
             "asym/asym-ear-1-r", "eyes/l-eye-trans-down", "eyes/l-eye-trans-up", "head/head-trans-up", "expression/x"]
    mods = {m.name: m for m in detail_modifiers(names)}
    assert mods["nose/nose-width1"].minus == "nose/nose-width1-decr"
    assert mods["nose/nose-width1"].plus == "nose/nose-width1-incr"
    assert mods["head/head-oval"].minus is None
    assert mods["asym/asym-ear-1"].plus == "asym/asym-ear-1-l"
    assert "head/head-trans" not in mods and "macrodetails/x" not in mods and "expression/x" not in mods


def _tiny_head():
    rng = np.random.default_rng(0)
    names = ("macrodetails/caucasian-female-young", "macrodetails/caucasian-male-young", "nose/nose-a-decr",
             "nose/nose-a-incr")
    verts = rng.standard_normal((6, 3))
    tv = [np.array([0, 1, 2]), np.arange(6), np.array([3]), np.array([3, 4])]
    td = [rng.standard_normal((len(v), 3)) for v in tv]
    offs = np.cumsum([0] + [len(v) for v in tv])
    return MakeHumanHead(vertices=verts, triangles=np.array([[0, 1, 2], [3, 4, 5]]), triangle_group=np.zeros(2, int),
                         group_names=("body",), target_names=names, target_offsets=offs,
                         target_vertex=np.concatenate(tv), target_delta=np.concatenate(td)), tv, td


def test_blender_matches_a_naive_sum():
    mh, tv, td = _tiny_head()
    b = MakeHumanBlender(mh)
    w = {"macrodetails/caucasian-male-young": 0.3, "nose/nose-a-incr": 0.7}
    ref = mh.vertices.copy()
    ref[tv[1]] += 0.3 * td[1]
    ref[tv[3]] += 0.7 * td[3]
    assert np.allclose(b.vertices(w), ref)
    ident = MakeHumanIdentity(MacroParams(gender=1.0, african=0.0, asian=0.0, caucasian=1.0), {"nose/nose-a": -0.5})
    ref2 = mh.vertices.copy()
    ref2[tv[1]] += td[1]
    ref2[tv[2]] += 0.5 * td[2]
    assert np.allclose(b.identity_vertices(ident), ref2)
    batch = b.vertices(np.stack([b.target_weight_vector(w)] * 2))
    assert batch.shape == (2, 6, 3) and np.allclose(batch[1], ref)
    with pytest.raises(InputError):
        b.vertices({"nope": 1.0})


def test_rigid_align_removes_a_rigid_motion():
    rng = np.random.default_rng(1)
    x = rng.standard_normal((50, 3))
    c, s = np.cos(0.3), np.sin(0.3)
    R = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])
    moved = x @ R.T + [0.1, -2.0, 0.5]
    assert np.allclose(rigid_align(moved, x, np.arange(50)), x, atol=1e-10)


@pytest.fixture(scope="module")
def mh(shared_data):
    from sphear_core.template.sources import load_makehuman

    return load_makehuman(shared_data)


def test_sampling_is_deterministic_and_valid(mh):
    b = MakeHumanBlender(mh)
    a = b.sample_identity(np.random.default_rng(5))
    a2 = b.sample_identity(np.random.default_rng(5))
    assert a == a2
    m = a.macro
    assert 1 <= m.age <= 90 and abs(m.african + m.asian + m.caucasian - 1) < 1e-6
    v = b.identity_vertices(a)
    assert v.shape == mh.vertices.shape and np.isfinite(v).all()


def test_makehuman_identities_land_on_the_template(mh, template):
    """A crude map (landmark similarity + closest points, no non-rigid steps) is enough to exercise the path."""
    from sphear_core.geometry.data import IdentityBuilder, MakeHumanIdentities
    from sphear_core.geometry.makehuman import crude_template_map

    m = crude_template_map(template, mh, iterations=0)
    assert (m.triangle[: template.n_skin_vertices] >= 0).mean() > 0.7
    src = MakeHumanIdentities(template, mh, m)
    assert np.abs(src.displacement(MakeHumanIdentity(MacroParams()))).max() < 1e-9  # the default is the reference
    child = src.displacement(MakeHumanIdentity(MacroParams(age=6.0)))
    adult = src.displacement(MakeHumanIdentity(MacroParams(age=40.0, gender=1.0, weight=0.8)))
    skin = template.vertices[: template.n_skin_vertices]
    size = lambda d: np.ptp(skin + d, axis=0).prod()  # noqa: E731
    assert size(child) < 0.8 * size(np.zeros_like(child)) < size(adult)
    out = IdentityBuilder(template).build(np.stack([child, adult]))
    assert (out["intersections"]["skin_in_eyeball"] == 0).all()
    assert out["placement"].eye_scale[0].max() < out["placement"].eye_scale[1].min()
    with pytest.raises(InputError):
        MacroParams(age=95.0)
