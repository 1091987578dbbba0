"""The exact gradient from one render against central differences of a supersampled energy.

The reference never sees the boundary integral: it renders the scene at 4×4 the resolution and
scores each sub-pixel with its pixel's cost (the area-weighted energy), then differences E across
±h. θ is drawn uniformly inside the middle 80 % of every range, 20 per scene at full resolution.

The direction must hold everywhere (cosine ≥ 0.99). Per component (those above 5 % of the norm)
the error is ≤ 10 % at every θ of every scene but the facade, whose worst θ reach 20 % against an
8×8 reference (docs/results.md, "Exact gradient"). There the gradient of the area-weighted energy from a
render at 4×4 the resolution (``supersample=4``) is within 10 % at every θ.
"""

from __future__ import annotations

import numpy as np
import pytest
from conftest import DATASETS

from workbench.objective import Objective
from workbench.scene import load_scene
from workbench.view import OrbitView

SCENES = ("three_blocks", "house", "mug", "silo")  # the facade: its own test below


def _render(obj: Objective, theta: np.ndarray, ss: int) -> np.ndarray:
    return obj.renderer.render(obj.model(theta), obj.camera_at(theta).scaled(ss), obj.label_ids)


def _area_weighted(obj: Objective, theta: np.ndarray, ss: int) -> float:
    """E as each label's share of each pixel times its cost (the energy the reference differences)."""
    cost = obj.likelihood.cost.astype(np.float64)
    L, H, W = cost.shape
    lm = _render(obj, theta, ss)
    share = np.stack([(lm.reshape(H, ss, W, ss) == k).sum(axis=(1, 3)) for k in range(L)]) / ss**2
    return float((share * cost).sum()) / obj.npix


def _energy_change(obj: Objective, a: np.ndarray, b: np.ndarray, ss: int) -> float:
    """E(a) − E(b) of the area-weighted energy, from the sub-pixels whose label differs (the rest
    cancel): the same number as two :func:`_area_weighted` calls, far fewer gathers."""
    la, lb = _render(obj, a, ss), _render(obj, b, ss)
    i, j = np.nonzero(la != lb)
    cost = obj.likelihood.cost
    change = cost[la[i, j], i // ss, j // ss].astype(np.float64) - cost[lb[i, j], i // ss, j // ss]
    return float(change.sum()) / ss**2 / obj.npix


def _reference(obj: Objective, theta: np.ndarray, h: float = 0.004, ss: int = 4) -> np.ndarray | None:
    """Central differences in θ (h of each range); None where a step changes the terminals."""
    span = obj.params.upper - obj.params.lower
    n = len(obj.model(theta).terminals)
    out = np.zeros(len(theta))
    for j in range(len(theta)):
        a, b = theta.copy(), theta.copy()
        a[j] += h * span[j]
        b[j] -= h * span[j]
        if j < obj.n_model and not len(obj.model(a).terminals) == len(obj.model(b).terminals) == n:
            return None  # a repeat count or a condition jumps inside the stencil
        out[j] = _energy_change(obj, a, b, ss) / (2 * h * span[j])
    return out


def _errors(g: np.ndarray, ref: np.ndarray, span: np.ndarray) -> tuple[float, float]:
    """Cosine, and the worst relative error of the components above 5 % of the norm."""
    g, ref = g * span, ref * span  # per unit of each range: components comparable
    big = np.abs(ref) > 0.05 * np.linalg.norm(ref)
    return (float(g @ ref / (np.linalg.norm(g) * np.linalg.norm(ref))),
            float(np.max(np.abs(g - ref)[big] / np.abs(ref[big]))))  # fmt: skip


def _compare(obj: Objective, thetas, ss: int = 4, supersample=(1,)) -> tuple[dict, dict, int]:
    """Per supersample factor of the gradient: the cosines and worst errors over ``thetas``."""
    span = obj.params.upper - obj.params.lower
    cosines, worst, skipped = {s: [] for s in supersample}, {s: [] for s in supersample}, 0
    for theta in thetas:
        ref = _reference(obj, theta, ss=ss)
        if ref is None:
            skipped += 1
            continue
        for s in supersample:
            c, w = _errors(obj.energy_and_gradient(theta, s)[1], ref, span)
            cosines[s].append(c)
            worst[s].append(w)
    return cosines, worst, skipped


def _thetas(obj: Objective) -> list[np.ndarray]:
    rng = np.random.default_rng(12)
    return [obj.params.from_unit(rng.uniform(0.1, 0.9, len(obj.params))) for _ in range(20)]


@pytest.mark.parametrize("name", SCENES)
def test_exact_gradient_matches_supersampled_differences(name):
    sc = load_scene(DATASETS / name)
    obj = Objective(sc.grammar, sc.camera, sc.likelihood, sc.parameters)
    cosines, worst, skipped = _compare(obj, _thetas(obj))
    cosines, worst = cosines[1], worst[1]
    assert skipped <= 4, f"{skipped} of 20 θ sit on a discrete jump"
    assert min(cosines) >= 0.99, (np.round(cosines, 4), name)
    assert np.median(worst) <= 0.10, (np.round(worst, 3), name)
    assert max(worst) <= 0.10, (np.round(worst, 3), name)  # the goal


def test_the_facades_gradient_meets_the_goal_supersampled():
    """The facade against an 8×8 reference (a 4×4 one is itself a few per cent off on its small
    windows): from one render 20 % off at its worst θ; the area-weighted energy's gradient from a
    render at 4×4 the resolution is within 10 % at every θ."""
    sc = load_scene(DATASETS / "facade")
    obj = Objective(sc.grammar, sc.camera, sc.likelihood, sc.parameters)
    thetas = _thetas(obj)
    cosines, worst, skipped = _compare(obj, thetas, ss=8, supersample=(1, 4))
    assert skipped <= 4, f"{skipped} of 20 θ sit on a discrete jump"
    assert min(cosines[1]) >= 0.99 and min(cosines[4]) >= 0.99, cosines
    assert np.median(worst[1]) <= 0.10 and max(worst[1]) <= 0.25, np.round(worst[1], 3)
    assert max(worst[4]) <= 0.10, np.round(worst[4], 3)  # the goal
    # what supersample=4 differentiates: the test's own area-weighted energy, rendered apart
    e4 = obj.energy_and_gradient(thetas[0], 4)[0]
    assert e4 == pytest.approx(_area_weighted(obj, thetas[0], 4), rel=1e-12)
    # and the reference's shortcut is that energy's change
    moved = thetas[0] + 0.01 * (obj.params.upper - obj.params.lower)
    whole = _area_weighted(obj, moved, 4) - _area_weighted(obj, thetas[0], 4)
    assert _energy_change(obj, moved, thetas[0], 4) == pytest.approx(whole, rel=1e-9)
    assert obj.supersampled_energy(thetas[0], 4) == e4 and obj.supersampled_energy(thetas[0], 1) == obj.energy(thetas[0])


def test_supersample_refuses_what_it_cannot_render():
    sc = load_scene(DATASETS / "three_blocks")
    obj = Objective(sc.grammar, sc.camera, sc.likelihood, sc.parameters)
    theta = obj.params.values
    for bad in (0, 9, 2.5, True, "2"):
        with pytest.raises(ValueError, match=r"supersample must be a whole number in 1\.\.8, got"):
            obj.energy_and_gradient(theta, bad)
    big = obj.scaled(3.2)  # 2048 × 1536: 5 × 2048 > 8192
    with pytest.raises(ValueError, match="supersample 5 makes a render 10240 pixels a side, more than 8192: use 4 or less"):
        big.energy_and_gradient(theta, 5)
    from workbench.render import default_renderer

    plain = Objective(sc.grammar, sc.camera, sc.likelihood, sc.parameters, default_renderer("pyrender"))
    with pytest.raises(ValueError, match="supersample needs terminal ids: the 'gl' renderer"):
        plain.energy_and_gradient(theta, 2)


def test_twins_need_the_same_view_too():
    # the same θg seen from two views is two label maps: a batch renders both, and the repeated θ once
    sc = load_scene(DATASETS / "three_blocks")
    base = Objective(sc.grammar, sc.camera, sc.likelihood, sc.parameters)
    view = OrbitView.around(sc.camera, base.model(base.params.values))
    obj = Objective(sc.grammar, sc.camera, sc.likelihood, sc.parameters, view=view).scaled(0.5)
    a = obj.params.values.copy()
    b = a.copy()
    b[obj.n_model] += 0.02 * (obj.params.upper[obj.n_model] - obj.params.lower[obj.n_model])
    thetas = [a, b, a.copy()]
    first, twin = obj.models(thetas).distinct([t[obj.n_model :].tobytes() for t in thetas])
    assert list(twin) == [0, 1, 0] and list(first) == [0, 1]
    renders = obj.renders
    batch = obj.energies(thetas)
    assert obj.renders - renders == 2
    alone = [obj.energy(t) for t in thetas]
    assert list(batch) == alone and alone[0] != alone[1]


def test_gradient_of_the_view():
    """With θv estimated, the view's components come from the same render."""
    sc = load_scene(DATASETS / "three_blocks")
    base = Objective(sc.grammar, sc.camera, sc.likelihood, sc.parameters)
    view = OrbitView.around(sc.camera, base.model(base.params.values))
    obj = Objective(sc.grammar, sc.camera, sc.likelihood, sc.parameters, view=view).scaled(0.5)
    rng = np.random.default_rng(3)
    thetas = []
    for _ in range(5):
        u = obj.params.to_unit(obj.params.values)
        u[: obj.n_model] = rng.uniform(0.3, 0.7, obj.n_model)
        u[obj.n_model :] += rng.uniform(-0.05, 0.05, len(u) - obj.n_model)
        thetas.append(obj.params.from_unit(np.clip(u, 0, 1)))
    cosines, worst, _ = _compare(obj, thetas, supersample=(1, 2))
    for s in (1, 2):
        assert min(cosines[s]) >= 0.99, (s, np.round(cosines[s], 4))
        assert max(worst[s]) <= 0.10, (s, np.round(worst[s], 3))


def test_one_render_per_gradient():
    sc = load_scene(DATASETS / "facade")
    obj = Objective(sc.grammar, sc.camera, sc.likelihood, sc.parameters)
    span = obj.params.upper - obj.params.lower
    theta = obj.params.values + 0.003 * span * np.sin(1 + np.arange(len(span)))  # off θ0's jump
    e, g = obj.energy_and_gradient(theta)
    assert obj.renders == 1 and obj.evaluations == 1
    assert e == pytest.approx(Objective(sc.grammar, sc.camera, sc.likelihood, sc.parameters).energy(theta))
    assert g.shape == (len(obj.params),) and np.isfinite(g).all()
    kept = obj.label_map(theta)  # the gradient's render, kept: no render
    assert obj.renders == 1
    obj.energy_and_gradient(theta, 2)  # one render at 2 × 2, not kept as θ's label map
    assert obj.renders == 2 and obj.label_map(theta) is kept and obj.renders == 2


def test_a_jump_falls_back_to_a_difference_of_e():
    """The facade's θ0 has exactly 17.5 / 3.5 = 5 floors: a step either way in facade.height or
    floor.height changes the terminals, so those components are one-sided differences of E."""
    sc = load_scene(DATASETS / "facade")
    obj = Objective(sc.grammar, sc.camera, sc.likelihood, sc.parameters)
    theta = obj.params.values
    _, g = obj.energy_and_gradient(theta)
    names = obj.params.names
    jumps = [names.index("facade.height"), names.index("floor.height")]
    assert obj.renders == 1 + len(jumps)
    plain = Objective(sc.grammar, sc.camera, sc.likelihood, sc.parameters)
    e2, g2 = obj.energy_and_gradient(theta, 2)  # supersampled, the difference is of E_2
    for j in jumps:
        h = 1e-3 * (obj.params.upper[j] - obj.params.lower[j])
        step = theta.copy()
        step[j] += h
        assert g[j] == pytest.approx((plain.energy(step) - plain.energy(theta)) / h, rel=1e-9)
        want = (plain.supersampled_energy(step, 2) - plain.supersampled_energy(theta, 2)) / h
        assert g2[j] == pytest.approx(want, rel=1e-9) and e2 == plain.supersampled_energy(theta, 2)


def test_the_papers_gradient_steps_inwards_and_skips_fixed_parameters():
    sc = load_scene(DATASETS / "three_blocks")
    obj = Objective(sc.grammar, sc.camera, sc.likelihood, sc.parameters).scaled(0.5)
    ps = obj.params
    theta = ps.values.copy()
    theta[0] = ps.upper[0]  # at the upper bound the step goes down
    g = obj.fd_gradient(theta, h=0.01)
    h = 0.01 * (ps.upper[0] - ps.lower[0])
    down = theta.copy()
    down[0] -= h
    plain = Objective(sc.grammar, sc.camera, sc.likelihood, sc.parameters).scaled(0.5)
    assert g[0] == pytest.approx((plain.energy(down) - plain.energy(theta)) / -h, rel=1e-12)
    assert np.isfinite(g).all() and np.count_nonzero(g[~ps.free]) == 0
