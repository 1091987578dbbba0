"""A facade grammar's starting point from the likelihoods' column and row profiles.

Coordinate sweeps from the properties' defaults settle in the first basin they reach: nine thin
bays where the photograph has three wide ones, one storey too many. Facade parsers read the
layout off projection profiles instead; so does this module, for a grammar that speaks the
facade vocabulary of ``artdeco.psml`` (its parameter names, not any Paris constant):

1. columns — ``bays`` even bays between ``margin.left`` and ``margin.right``, each with a window
   of ``window.fill`` of the bay: the layout whose window columns cover the most window evidence;
2. rows — inside those columns, ``floors`` window rows (the last the attic's), the first at
   ``ground.height + window.sill``, each ``window.height`` high, one every ``floor.height``;
3. balconies — right under those window rows, ``balcony.height`` high and ``balcony.fill`` of
   the bay wide (the sill grown to hold them, the ground floor shrunk by as much);
4. bands — the storey ``band.lower`` from the bottom and ``band.upper`` from the top whose
   balcony strip holds balcony evidence across the whole bay band: a continuous balcony.

Each is an exhaustive search over a grid spanning the parameters' own bounds, on 1-D profiles
of the energy's own per-pixel costs, c = −log p(window) + log p(the likeliest other facade
label), negative where a window explains a pixel best (for balconies −log p(balcony) +
log p(wall)): the cost of a layout is the sum of c over its windows, read off a cumulative
sum. The few best layouts go to the energy itself, with the defaults, and the fit starts at the
lowest (:func:`best_start`). A grammar without these names keeps its defaults.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from .likelihood import Likelihood
    from .objective import Objective
    from .psml import ParameterSet

COLUMNS = ("bays", "margin.left", "margin.right", "window.fill")
SIDES = ("side.bays", "side.bay", "side.window.fill")  # artdeco_groups.psml: bays of another width at each end
ROWS = ("ground.height", "floor.height", "floors", "window.sill", "window.height")
STOREY = ("attic.height",)  # set to the storey height found: the attic is the top window row
BALCONY = ("balcony.height", "balcony.fill")  # read under the window rows found (ROWS must be free)
BAND = ("band.lower", "band.upper", "band.height", "band.window.height")  # continuous balconies
# grid points per continuous parameter. "sides" (a 4-D grid) was 24 until 2026-12-20: 16 took
# the side search from 0.8 to 0.17 s (the start's profiles 1.2 → 0.5 s) and moved the oracle on
# 1–49 88.12 → 88.23 % and the fits on 40–49 82.12 → 82.32 % (rows at 20 instead of 28: 82.34 %,
# class average 81.79 → 81.15 %)
GRID = {"columns": 48, "sides": 16, "rows": 28, "balcony": 40}
KEEP = 4  # bay counts × storey counts proposed to the energy


def window_cost(likelihood: Likelihood) -> np.ndarray | None:
    """(H, W): the energy's cost of window minus the least cost of the facade's other labels
    (wall, balcony, door, shop): negative where a window explains a pixel best, positive on a
    shop or a balcony as on a wall. None without window and wall labels."""
    labels = likelihood.labels
    if "window" not in labels or "wall" not in labels:
        return None
    others = [labels.index(k) for k in ("wall", "balcony", "door", "shop") if k in labels]
    return likelihood.cost[labels.index("window")] - likelihood.cost[others].min(0)


def balcony_cost(likelihood: Likelihood) -> np.ndarray | None:
    """(H, W): the energy's cost of balcony minus wall's, the label a balcony replaces under a
    window: negative where a balcony explains a pixel better. None without both labels."""
    labels = likelihood.labels
    if "balcony" not in labels or "wall" not in labels:
        return None
    return likelihood.cost[labels.index("balcony")] - likelihood.cost[labels.index("wall")]


def roof_line(likelihood: Likelihood, height: float) -> float:
    """Where the facade ends and roof or sky begins (units from the bottom): the split of the
    rows that puts the most roof-or-sky evidence above it and the most wall evidence below.
    Windows count for neither side (dormers stand in the roof). The photo's top without both labels."""
    labels = likelihood.labels
    above = [labels.index(k) for k in ("roof", "sky") if k in labels]
    below = [labels.index(k) for k in ("wall", "balcony", "door", "shop") if k in labels]
    if not above or not below:
        return height
    c = likelihood.cost
    r = (c[above].min(0) - c[below].min(0)).mean(1)[::-1]  # bottom to top: < 0 where roof or sky
    from_top = np.concatenate([np.cumsum(r[::-1])[::-1], [0.0]])  # the sum of r from row k up
    return float(np.argmin(from_top) * height / len(r))


def _cumulative(profile: np.ndarray, length: float) -> Callable[[np.ndarray], np.ndarray]:
    """S(u): the profile's sum from 0 to u (grammar units along an axis ``length`` long)."""
    n = len(profile)
    sums = np.concatenate([[0.0], np.cumsum(profile)])
    knots = np.arange(n + 1.0)
    return lambda u: np.interp(np.clip(u * (n / length), 0, n), knots, sums)


def _axis(params: ParameterSet, name: str, n: int) -> np.ndarray:
    p = params[name]
    return np.linspace(p.min, p.max, n)


def _round(x: float) -> int:
    return int(np.floor(x + 0.5))  # how the grammars round a count


def _counts(params: ParameterSet, name: str, least: int = 1) -> range:
    """The counts a parameter's bounds allow (never empty: the grammars clamp a count at ``least``)."""
    p = params[name]
    lo = max(least, _round(p.min))
    return range(lo, max(lo, _round(p.max)) + 1)


def _groups(width: float, left, right, bays: int, sides: int = 0, side=0.0) -> list[tuple]:
    """The grammars' bay groups across the bay band, as (x0, bay width, count, kind): ``sides``
    bays of ``side`` at each end (held to 40 % of the band), ``bays`` centre bays sharing the
    rest. ``left``, ``right`` and ``side`` may be numbers or arrays of one shape."""
    band = np.maximum(0.1, width - left - right)
    sidew = np.minimum(sides * side, 0.4 * band) if sides else 0.0
    out = [(left + sidew, (band - 2 * sidew) / bays, bays, "centre")]
    if sides:
        sbay = np.maximum(0.05, sidew / sides)  # a repeat needs a size > 0
        out += [(left, sbay, sides, "side"), (left + band - sidew, sbay, sides, "side")]
    return out


def _window_cost(S, groups: list[tuple], fills: np.ndarray) -> np.ndarray:
    """(…, len(fills)): the summed cost of the groups' windows, ``fills`` of a bay wide, centred."""
    total = 0.0
    for x0, bw, m, _ in groups:
        half = fills * np.asarray(bw)[..., None] / 2
        for j in range(m):
            c = np.asarray(x0 + (j + 0.5) * bw)[..., None]
            total = total + (S(c + half) - S(c - half))
    return total


def _column_profile(cost: np.ndarray) -> np.ndarray:
    """(W,): the mean cost per pixel column over rows weighted by their window evidence."""
    evidence = np.clip(-cost, 0, None).mean(1)
    w = np.clip(evidence - np.median(evidence), 0, None)
    return (w / max(w.sum(), 1e-12)) @ cost


def columns(cost: np.ndarray, width: float, params: ParameterSet) -> list[tuple[float, dict[str, float]]]:
    """Even window bays: for each bay count, the (margins, fill) whose windows' summed cost is
    least, as (cost, layout), best first. The rows are weighted by how much window evidence
    each holds, so storeys count and the shop does not."""
    S = _cumulative(_column_profile(cost), width)
    n = GRID["columns"]
    left, right = np.meshgrid(_axis(params, "margin.left", n), _axis(params, "margin.right", n), indexing="ij")
    fills = _axis(params, "window.fill", n)
    found = []
    for bays in _counts(params, "bays"):
        total = _window_cost(S, _groups(width, left, right, bays), fills)
        i = np.unravel_index(np.argmin(total), total.shape)
        found.append((float(total[i]), {"bays": float(bays), "margin.left": float(left[i[:2]]),
                                        "margin.right": float(right[i[:2]]),
                                        "window.fill": float(fills[i[2]])}))  # fmt: skip
    return sorted(found, key=lambda t: t[0])


def sides(cost: np.ndarray, width: float, params: ParameterSet) -> list[tuple[float, dict[str, float]]]:
    """Two kinds of bay (``artdeco_groups.psml``): ``side.bays`` bays of ``side.bay`` at each end
    of the bay band (at most 40 % of it), the ``bays`` centre bays sharing the rest; for each
    (side count ≥ 1, centre count) the layout of least summed window cost, as :func:`columns`.
    The side windows' and the centre windows' fills are chosen apart: their costs add."""
    S = _cumulative(_column_profile(cost), width)
    n = GRID["sides"]
    left, right, side = np.meshgrid(_axis(params, "margin.left", n), _axis(params, "margin.right", n),
                                    _axis(params, "side.bay", n), indexing="ij")  # fmt: skip
    sfills, fills = _axis(params, "side.window.fill", n), _axis(params, "window.fill", n)
    found = []
    for k in (k for k in _counts(params, "side.bays", least=0) if k >= 1):
        side_cost = _window_cost(S, _groups(width, left, right, 1, k, side)[1:], sfills)  # the same for any centre
        tiny = np.minimum(k * side, 0.4 * np.maximum(0.1, width - left - right)) / k < 0.05
        js = side_cost.argmin(-1)
        for bays in _counts(params, "bays"):
            centre_cost = _window_cost(S, _groups(width, left, right, bays, k, side)[:1], fills)
            total = side_cost.min(-1) + centre_cost.min(-1)
            total[tiny] = np.inf  # side bays under 0.05: the grammar's repeat tiles them otherwise
            i = np.unravel_index(np.argmin(total), total.shape)
            found.append((float(total[i]), {"bays": float(bays), "margin.left": float(left[i]),
                                            "margin.right": float(right[i]),
                                            "window.fill": float(fills[centre_cost.argmin(-1)[i]]),
                                            "side.bays": float(k), "side.bay": float(side[i]),
                                            "side.window.fill": float(sfills[js[i]])}))  # fmt: skip
    return sorted(found, key=lambda t: t[0])


def window_columns(layout: dict[str, float], width: float, width_px: int, balconies: bool = False) -> np.ndarray:
    """The pixel columns (W,) bool that a column layout puts windows in (its balconies in, with
    ``balconies``: ``balcony.fill`` of every bay)."""
    k = _round(layout.get("side.bays", 0.0))
    groups = _groups(width, layout["margin.left"], layout["margin.right"], max(1, _round(layout["bays"])),
                     k, layout.get("side.bay", 0.0))  # fmt: skip
    fill = {"centre": layout["window.fill"], "side": layout.get("side.window.fill", 0.0)}
    if balconies:
        fill = dict.fromkeys(fill, min(1.0, layout["balcony.fill"]))
    x = (np.arange(width_px) + 0.5) * (width / width_px)
    inside = np.zeros(width_px, bool)
    for x0, bw, m, kind in groups:
        for j in range(m):
            inside |= np.abs(x - (x0 + (j + 0.5) * bw)) < fill[kind] * bw / 2
    return inside


def rows(cost: np.ndarray, height: float, cols: np.ndarray, params: ParameterSet,
         top: float | None = None) -> list[tuple[float, dict[str, float]]]:  # fmt: skip
    """Storeys inside the window columns: for each count of floors, the (ground, storey height,
    sill, window height) whose window rows' summed cost is least, as (cost, layout), best first;
    the storeys end below the photo's top and at most half a storey above ``top`` (the
    :func:`roof_line`: so a row of dormers is not a storey)."""
    top = height if top is None else top
    S = _cumulative(cost[:, cols].mean(1)[::-1], height)  # bottom to top, as y runs
    n = GRID["rows"]
    ground, storey, sill, tall = np.meshgrid(*(_axis(params, k, n) for k in ("ground.height", "floor.height",
                                                                            "window.sill", "window.height")),
                                             indexing="ij")  # fmt: skip
    fits = sill + tall < storey  # a window inside its storey
    found = []
    total = np.zeros_like(ground)
    counts = _counts(params, "floors")
    for floors in range(1, counts[-1] + 1):
        low = ground + (floors - 1) * storey + sill
        total += S(low + tall) - S(low)
        if floors < counts[0]:
            continue
        end = ground + floors * storey
        c = np.where(fits & (end < height) & (end <= top + storey / 2), total, np.inf)
        i = np.unravel_index(np.argmin(c), c.shape)
        if np.isfinite(c[i]):
            found.append((float(c[i]), {"ground.height": float(ground[i]), "floor.height": float(storey[i]),
                                        "floors": float(floors), "window.sill": float(sill[i]),
                                        "window.height": float(tall[i])}))  # fmt: skip
    return sorted(found, key=lambda t: t[0])


def balconies(cost: np.ndarray, size: tuple[float, float], layout: dict[str, float],
               params: ParameterSet) -> dict[str, float]:  # fmt: skip
    """Balconies right under a layout's window rows: the height and fill whose balconies sum the
    least balcony ``cost`` (:func:`balcony_cost`), as changes to ``layout``; empty when no
    balcony beats the wall. The grammars hang a balcony from its window's sill, at most as tall
    as the sill, which the windows' profile cannot tell from the ground floor's height (only
    their sum places the windows); so the sill grows to hold the balcony and the ground floor
    shrinks by as much, the windows staying where they are."""
    width, height = size
    h_px, w_px = cost.shape
    ground, storey, sill = layout["ground.height"], layout["floor.height"], layout["window.sill"]
    room = _sill_room(layout, params)
    bottoms = ground + sill + storey * np.arange(_round(layout["floors"]))  # the window rows' feet
    cols = window_columns(layout, width, w_px)
    if room <= 0 or not cols.any():
        return {}
    S = _cumulative(cost[:, cols].mean(1)[::-1], height)
    tall = _axis(params, "balcony.height", GRID["balcony"])
    tall = tall[tall <= room]
    total = (S(bottoms[:, None]) - S(bottoms[:, None] - tall)).sum(0)
    if not len(tall) or total.min() >= 0:
        return {}
    bh = float(tall[np.argmin(total)])
    y = height - (np.arange(h_px) + 0.5) * (height / h_px)  # each pixel row's height, bottom up
    under = ((y[:, None] > bottoms - bh) & (y[:, None] < bottoms)).any(1)
    out = {"balcony.height": bh, **_grown_sill(layout, bh)}
    if not under.any():  # balconies thinner than a pixel row: nothing to read their width from
        return out
    Sx = _cumulative(cost[under].mean(0), width)
    k = _round(layout.get("side.bays", 0.0))
    groups = _groups(width, layout["margin.left"], layout["margin.right"], max(1, _round(layout["bays"])),
                     k, layout.get("side.bay", 0.0))  # fmt: skip
    fills = _axis(params, "balcony.fill", GRID["balcony"])
    return {**out, "balcony.fill": float(fills[np.argmin(_window_cost(Sx, groups, fills))])}


def _sill_room(layout: dict[str, float], params: ParameterSet) -> float:
    """The tallest sill a layout's storeys allow, its windows staying where they are (the ground
    floor gives up what the sill gains): below every storey's window, the attic's included."""
    room = min(params["window.sill"].max, layout["floor.height"] - layout["window.height"],
               layout["window.sill"] + layout["ground.height"] - params["ground.height"].min)  # fmt: skip
    if "attic.window.height" in layout:  # the start makes the attic a storey of floor.height
        room = min(room, layout["floor.height"] - layout["attic.window.height"])
    return room


def _grown_sill(layout: dict[str, float], height: float) -> dict[str, float]:
    """The sill grown to hold something ``height`` tall hung from it, the ground floor shorter by as much."""
    sill = max(layout["window.sill"], height)
    return {"window.sill": sill, "ground.height": layout["ground.height"] + layout["window.sill"] - sill}


def bands(cost: np.ndarray, size: tuple[float, float], layout: dict[str, float],
          params: ParameterSet) -> dict[str, float]:  # fmt: skip
    """Continuous balconies: ``band.lower`` (the storey that many from the bottom, 0 none) and
    ``band.upper`` (from the top, the attic 1) where the balcony strip under a storey's windows
    holds more balcony evidence across the whole bay band than under its windows alone, and the
    ``band.height`` that makes the most of it; their windows as tall as the others. ``layout``
    must hold the balconies (:func:`balconies` or the defaults); a band hangs from the sill too."""
    width, height = size
    w_px = cost.shape[1]
    floors = _round(layout["floors"])
    feet = layout["ground.height"] + layout["window.sill"] + layout["floor.height"] * np.arange(floors)
    x = (np.arange(w_px) + 0.5) * (width / w_px)
    band = (x > layout["margin.left"]) & (x < width - layout["margin.right"])
    A = _cumulative(cost[:, band].sum(1)[::-1], height)  # pixel sums, so the two kinds compare
    B = _cumulative(cost[:, window_columns(layout, width, w_px, balconies=True)].sum(1)[::-1], height)
    single = B(feet) - B(feet - layout["balcony.height"])  # (floors,) each storey's own balconies
    tall = _axis(params, "band.height", GRID["balcony"])
    tall = tall[tall <= max(layout["window.sill"], _sill_room(layout, params))][:, None]  # the sill grows to hold it
    if not len(tall):
        return {}
    gain = np.minimum(A(feet) - A(feet - tall) - single, 0.0)  # (heights, floors): < 0 where a band wins
    best = (0.0, 0, 0, 0)
    for lower in _counts(params, "band.lower", least=0):
        for upper in _counts(params, "band.upper", least=0):
            ks = {k for k in (lower - 1 if lower else None, floors - upper if upper else None)
                  if k is not None and 0 <= k < floors}  # fmt: skip
            if not ks:
                continue
            total = gain[:, sorted(ks)].sum(1)
            j = int(np.argmin(total))
            if total[j] < best[0]:
                best = (float(total[j]), lower, upper, j)
    _, lower, upper, j = best
    out = {"band.lower": float(lower), "band.upper": float(upper)}
    if not (lower or upper):
        return out
    return {**out, "band.height": float(tall[j, 0]), "band.window.height": layout["window.height"],
            **_grown_sill(layout, float(tall[j, 0]))}  # fmt: skip


def profile_starts(params: ParameterSet, likelihood: Likelihood, size: tuple[float, float],
                   keep: int = KEEP) -> list[dict[str, float]]:  # fmt: skip
    """Starting values (name → value) for ``params``, the profiles' best first: the ``keep``
    best column layouts (one per bay count, and per side-bay count where the grammar has side
    bays), each with the ``keep`` best storey counts found inside the best layout's window
    columns (the column layouts alone when the storeys' names are missing or fixed, or no storey
    fits). Empty when the grammar lacks (or fixes) the column names or the likelihoods lack
    window and wall. ``size``: the facade's width and height in grammar units, spanning the
    likelihoods' image. Each start's balconies and continuous balconies are read under its own
    window rows (:func:`balconies`, :func:`bands`) where the grammar has those names free and
    the likelihoods a balcony label; the attic's window height keeps its value. The profiles
    cannot tell every layout apart (a row of dormers spaced like a storey), so the fit lets the
    energy itself choose among these (:func:`best_start`)."""
    free = {p.name for p in params.params if not p.fixed}
    cost = window_cost(likelihood)
    if cost is None or not free.issuperset(COLUMNS):
        return []
    width, height = size
    cols = columns(cost, width, params)
    if free.issuperset(SIDES):
        cols = sorted([(c, {**g, "side.bays": 0.0}) for c, g in cols] + sides(cost, width, params),
                      key=lambda t: t[0])  # fmt: skip
    cols = cols[:keep]
    mask = window_columns(cols[0][1], width, cost.shape[1])
    storeys = rows(cost, height, mask, params, roof_line(likelihood, height))[:keep] \
        if free.issuperset(ROWS) and mask.any() else []  # fmt: skip
    if not storeys:
        return [_clipped(params, c) for _, c in cols]
    h_px, w_px = cost.shape  # a column layout's cost grows with the width, a storey's with the height
    starts = sorted(((a / w_px + b / h_px, {**c, **r}) for a, c in cols for b, r in storeys), key=lambda t: t[0])
    bcost = balcony_cost(likelihood) if free.issuperset(BALCONY) else None
    starts = [g if bcost is None else {**g, **balconies(bcost, size, {**params.as_dict(), **g}, params)}
              for _, g in starts]  # fmt: skip
    if bcost is not None and free.issuperset(BAND):
        starts = [{**g, **bands(bcost, size, {**params.as_dict(), **g}, params)} for g in starts]
    return [_clipped(params, {**g, **{k: g["floor.height"] for k in STOREY if k in free}}) for g in starts]


def _clipped(params: ParameterSet, guess: dict[str, float]) -> dict[str, float]:
    return {k: float(np.clip(v, params[k].min, params[k].max)) for k, v in guess.items()}


def best_start(objective: Objective, likelihood: Likelihood, size: tuple[float, float]) -> np.ndarray:
    """θ0 for ``objective``: whichever of the properties' defaults and the :func:`profile_starts`
    has the lowest energy under ``objective`` (one batch; never a worse start than the defaults)."""
    ps = objective.params
    starts = profile_starts(ps, likelihood, size)
    if not starts:
        return ps.values
    cands = [ps.values] + [ps.with_values(g).values for g in starts]
    return cands[int(np.argmin(objective.energies(cands)))]
