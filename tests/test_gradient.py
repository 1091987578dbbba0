"""The exact gradient from one render against central differences of a supersampled energy.

The reference never sees the boundary integral: it renders the scene at 4×4 the resolution and
scores each sub-pixel with its pixel's cost (the area-weighted energy), then differences E across
±h. θ is drawn uniformly inside the middle 80 % of every range, 20 per scene at full resolution.

The direction must hold everywhere (cosine ≥ 0.99). Per component (those above 5 % of the norm)
the error is ≤ 10 % at every θ of every scene but the facade, whose worst θ reach 15–22 %: its
slanted silhouettes are staircases of storeys sliding along them at different rates (README,
"Exact gradient").
"""

from __future__ import annotations

import numpy as np
import pytest
from conftest import DATASETS

from workbench.objective import Objective
from workbench.scene import load_scene
from workbench.view import OrbitView

SCENES = ("three_blocks", "facade", "house", "mug", "silo")
SS = 4


def _supersampled(obj: Objective):
    cam = obj.camera.scaled(SS)
    cost = obj.likelihood.cost
    rows, cols = np.indices((cam.height, cam.width))
    rows, cols = rows // SS, cols // SS

    def energy(theta):
        lm = obj.renderer.render(obj.model(theta), obj.camera_at(theta).scaled(SS), obj.label_ids)
        return cost[lm.astype(np.intp), rows, cols].sum(dtype=np.float64) / (SS * SS) / obj.npix

    return energy


def _reference(obj: Objective, theta: np.ndarray, h: float = 0.004) -> np.ndarray | None:
    """Central differences in θ (h of each range); None where a step changes the terminals."""
    energy = _supersampled(obj)
    span = obj.params.upper - obj.params.lower
    n = len(obj.model(theta).terminals)
    out = np.zeros(len(theta))
    for j in range(len(theta)):
        a, b = theta.copy(), theta.copy()
        a[j] += h * span[j]
        b[j] -= h * span[j]
        if j < obj.n_model and not len(obj.model(a).terminals) == len(obj.model(b).terminals) == n:
            return None  # a repeat count or a condition jumps inside the stencil
        out[j] = (energy(a) - energy(b)) / (2 * h * span[j])
    return out


def _compare(obj: Objective, thetas) -> tuple[list[float], list[float], int]:
    span = obj.params.upper - obj.params.lower
    cosines, worst, skipped = [], [], 0
    for theta in thetas:
        ref = _reference(obj, theta)
        if ref is None:
            skipped += 1
            continue
        _, g = obj.energy_and_gradient(theta)
        g, ref = g * span, ref * span  # per unit of each range: components comparable
        cosines.append(float(g @ ref / (np.linalg.norm(g) * np.linalg.norm(ref))))
        big = np.abs(ref) > 0.05 * np.linalg.norm(ref)
        worst.append(float(np.max(np.abs(g - ref)[big] / np.abs(ref[big]))))
    return cosines, worst, skipped


@pytest.mark.parametrize("name", SCENES)
def test_exact_gradient_matches_supersampled_differences(name):
    sc = load_scene(DATASETS / name)
    obj = Objective(sc.grammar, sc.camera, sc.likelihood, sc.parameters)
    rng = np.random.default_rng(12)
    thetas = [obj.params.from_unit(rng.uniform(0.1, 0.9, len(obj.params))) for _ in range(20)]
    cosines, worst, skipped = _compare(obj, thetas)
    assert skipped <= 4, f"{skipped} of 20 θ sit on a discrete jump"
    assert min(cosines) >= 0.99, (np.round(cosines, 4), name)
    assert np.median(worst) <= 0.10, (np.round(worst, 3), name)
    # the goal, ≤ 10 % at every θ, holds but on the facade (22 % at its worst θ: README)
    assert max(worst) <= (0.25 if name == "facade" else 0.10), (np.round(worst, 3), name)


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
    cosines, worst, _ = _compare(obj, thetas)
    assert min(cosines) >= 0.99, np.round(cosines, 4)
    assert max(worst) <= 0.10, np.round(worst, 3)


def test_one_render_per_gradient():
    sc = load_scene(DATASETS / "facade")
    obj = Objective(sc.grammar, sc.camera, sc.likelihood, sc.parameters)
    span = obj.params.upper - obj.params.lower
    theta = obj.params.values + 0.003 * span * np.sin(1 + np.arange(len(span)))  # off θ0's jump
    e, g = obj.energy_and_gradient(theta)
    assert obj.renders == 1 and obj.evaluations == 1
    assert e == pytest.approx(Objective(sc.grammar, sc.camera, sc.likelihood, sc.parameters).energy(theta))
    assert g.shape == (len(obj.params),) and np.isfinite(g).all()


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
    for j in jumps:
        h = 1e-3 * (obj.params.upper[j] - obj.params.lower[j])
        step = theta.copy()
        step[j] += h
        assert g[j] == pytest.approx((plain.energy(step) - plain.energy(theta)) / h, rel=1e-9)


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
