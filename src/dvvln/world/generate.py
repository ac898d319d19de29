"""``generate_house``: one procedural house from a seeded generator.

Runs the stages in a fixed order on the numpy Generator passed in (floor plan, then
furniture, then viewpoints, excluded twin viewpoints, graph edges, stitching of
disconnected parts, line of sight, yaws), retrying a draw that fails the checks, so one
seed gives one house. Viewpoint ids come from a second generator and are unique across
the world.
"""

from __future__ import annotations

import math
from typing import Optional

import numpy as np

from dvvln.world.furnish import furnish
from dvvln.world.house import House, HouseShape, LayoutError, Viewpoint
from dvvln.world.plan import plan_house
from dvvln.world.viewpoints import build_edges, components, place_viewpoints, walls_per_floor


def generate_house(rng: np.random.Generator, id_rng: np.random.Generator, scan: str, shape: HouseShape,
                   used_ids: set[str], max_tries: int = 30) -> House:
    """One house from the generator's next draws (retrying draws that fail the checks)."""
    last_error: Optional[Exception] = None
    for _ in range(max_tries):
        try:
            return _generate_once(rng, id_rng, scan, shape, used_ids)
        except LayoutError as error:
            last_error = error
    raise RuntimeError(f"could not lay out house {scan} in {max_tries} draws: {last_error}")


def _generate_once(rng: np.random.Generator, id_rng: np.random.Generator, scan: str, shape: HouseShape,
                   used_ids: set[str]) -> House:
    floor_z, rooms, doors, stairs, W, D = plan_house(rng, shape)
    objects = furnish(rng, rooms, doors, floor_z, W, D)
    records = place_viewpoints(rng, shape, rooms, doors, stairs, objects, floor_z)
    # excluded twins: overlapping captures the simulator leaves out, as in Matterport
    twins = []
    for k, rec in enumerate(list(records)):
        if rec["kind"] == "room" and "stair_end" not in rec and rng.random() < shape.excluded_prob:
            twin = dict(rec)
            twin["x"] += float(rng.uniform(-0.25, 0.25))
            twin["y"] += float(rng.uniform(-0.25, 0.25))
            twin["included"] = False
            twin["twin_of"] = k
            twins.append(twin)
    records.extend(twins)
    order = {id(rec): i for i, rec in enumerate(records)}
    for s in stairs:
        s.viewpoints = [order[key] for key in s.viewpoints]
    n = len(records)
    positions = np.array([[r["x"], r["y"], r["z"]] for r in records])
    floors = np.array([r["floor"] for r in records])
    kinds = [r["kind"] for r in records]
    walls = walls_per_floor(rooms, doors, len(floor_z))
    included = np.array([r.get("included", True) for r in records])
    inc_idx = [i for i in range(n) if included[i]]
    inc_map = {old: new for new, old in enumerate(inc_idx)}
    sub_edges = build_edges(shape, positions[inc_idx], floors[inc_idx], [kinds[i] for i in inc_idx], walls,
                             [[inc_map[v] for v in s.viewpoints] for s in stairs])
    edges = {(inc_idx[a], inc_idx[b]) for a, b in sub_edges}
    # stitch components that the thinning or the furniture separated
    for _ in range(n):
        comps = components(n, edges, inc_idx)
        if len(comps) <= 1:
            break
        small = comps[0]
        others = [v for c in comps[1:] for v in c]
        best = None
        for a in small:
            for b in others:
                if floors[a] != floors[b] or kinds[a] == "stairs" or kinds[b] == "stairs":
                    continue
                dist = float(np.linalg.norm(positions[a, :2] - positions[b, :2]))
                if dist > 7.0 or (best is not None and dist >= best[0]):
                    continue
                if walls[floors[a]].clear(positions[a:a + 1, :2], positions[b:b + 1, :2])[0]:
                    best = (dist, a, b)
        if best is None:
            raise LayoutError("viewpoint graph is not connected")
        edges.add((min(best[1], best[2]), max(best[1], best[2])))
    if len(inc_idx) < 6:
        raise LayoutError("too few viewpoints")
    # excluded twins copy the links of the viewpoint they shadow
    for i in range(n):
        if not included[i]:
            k = records[i]["twin_of"]
            for a, b in list(edges):
                if k in (a, b) and included[a] and included[b]:
                    other = b if a == k else a
                    edges.add((min(i, other), max(i, other)))
    visible = np.zeros((n, n), dtype=bool)
    for f in range(len(floor_z)):
        idx = np.where(floors == f)[0]
        if len(idx) < 2:
            continue
        ii, jj = np.triu_indices(len(idx), 1)
        pa, pb = positions[idx[ii], :2], positions[idx[jj], :2]
        near = ((pa - pb) ** 2).sum(-1) <= 12.0 ** 2
        ok = np.zeros(len(ii), dtype=bool)
        ok[near] = walls[f].clear(pa[near], pb[near])
        visible[idx[ii[ok]], idx[jj[ok]]] = True
    for s in stairs:
        for a in s.viewpoints:
            for b in s.viewpoints:
                if a != b:
                    visible[a, b] = True
    for a, b in edges:
        visible[a, b] = True
    visible |= visible.T
    np.fill_diagonal(visible, False)
    viewpoints = []
    for i, rec in enumerate(records):
        vid = _new_id(id_rng, used_ids)
        viewpoints.append(Viewpoint(
            index=i, id=vid, floor=int(rec["floor"]), pos=(float(rec["x"]), float(rec["y"]), float(rec["z"])),
            kind=rec["kind"], room=int(rec["room"]), height=float(rec["height"]),
            yaw=float(rng.uniform(0.0, 2.0 * math.pi)), door=rec.get("door"), stair=rec.get("stair"),
            included=bool(rec.get("included", True)), twin=rec.get("twin_of")))
    return House(scan, floor_z, rooms, doors, stairs, objects, viewpoints, edges, walls, visible)


def _new_id(id_rng: np.random.Generator, used: set[str]) -> str:
    while True:
        value = id_rng.bytes(16).hex()
        if value not in used:
            used.add(value)
            return value
