"""Viewpoints and the navigation graph of a furnished house.

Viewpoints sit on a jittered grid inside rooms (clear of furniture and stair runs), in
doorways and along the stairs (``place_viewpoints``); edges join unobstructed neighbours
within a few metres, thinned Gabriel-style so degrees resemble the real graphs, and
chain each flight of stairs (``build_edges``). Also the walls of each floor, which block
lines of sight, and the connected components used to stitch the graph together.
"""

from __future__ import annotations

import numpy as np

from dvvln.world import catalog
from dvvln.world.geometry import Walls
from dvvln.world.house import CAMERA_HEIGHT, STAIR_STEPS, STAIRWELL, Door, HouseShape, Obj, Room, Stair


def walls_per_floor(rooms: list[Room], doors: list[Door], n_floors: int) -> list[Walls]:
    out = []
    for f in range(n_floors):
        segments = []
        for room in rooms:
            if room.floor == f:
                segments.extend((axis, c, lo, hi) for axis, c, lo, hi, _ in room.sides())
        apertures = [(d.axis, d.c, d.lo, d.hi) for d in doors if d.floor == f]
        out.append(Walls.build(segments, apertures))
    return out


def _blocked_by_furniture(objects_by_room: dict[int, list[tuple[float, float, float, float]]], room: int,
                          x: float, y: float, clearance: float = 0.3) -> bool:
    for x0, y0, x1, y1 in objects_by_room.get(room, []):
        if x0 - clearance < x < x1 + clearance and y0 - clearance < y < y1 + clearance:
            return True
    return False


def place_viewpoints(rng: np.random.Generator, shape: HouseShape, rooms: list[Room], doors: list[Door],
                      stairs: list[Stair], objects: list[Obj], floor_z: list[float]) -> list[dict]:
    """Viewpoint records (without ids yet): room grid, doorways, stairs."""
    solid: dict[int, list[tuple[float, float, float, float]]] = {}
    for o in objects:
        if o.placement in (catalog.WALL, catalog.CENTER) and o.half[2] * 2 > 0.1 and o.name != "door":
            solid.setdefault(o.room, []).append(o.footprint())
    stair_keepout: dict[int, list[tuple[float, float, float, float]]] = {}
    for s in stairs:
        x_lo, x_hi = sorted((s.foot[0], s.top[0]))
        for r in s.rooms:
            stair_keepout.setdefault(r, []).append((x_lo, rooms[r].y0, x_hi, rooms[r].y1))
    vps: list[dict] = []

    def new(floor: int, x: float, y: float, kind: str, room: int, **extra) -> dict:
        height = CAMERA_HEIGHT + float(rng.uniform(-0.06, 0.06))
        rec = dict(floor=floor, x=x, y=y, z=floor_z[floor] + height, height=height, kind=kind, room=room, **extra)
        vps.append(rec)
        return rec

    sp = shape.grid_spacing
    for room in rooms:
        if room.type == STAIRWELL:
            continue
        w, d = room.x1 - room.x0, room.y1 - room.y0
        nx = max(1, int(round((w - 0.3) / sp)))
        ny = max(1, int(round((d - 0.3) / sp)))
        got = 0
        for i in range(nx):
            for j in range(ny):
                base_x = room.x0 + (i + 0.5) * w / nx
                base_y = room.y0 + (j + 0.5) * d / ny
                for attempt in range(8):
                    jitter = 0.25 if attempt == 0 else 0.25 + 0.12 * attempt
                    x = base_x + float(rng.uniform(-jitter, jitter))
                    y = base_y + float(rng.uniform(-jitter, jitter))
                    if not room.contains(x, y, margin=0.45):
                        continue
                    if _blocked_by_furniture(solid, room.id, x, y) or _blocked_by_furniture(stair_keepout, room.id, x, y, 0.4):
                        continue
                    new(room.floor, x, y, "room", room.id)
                    got += 1
                    break
        if got == 0:
            cx, cy = room.center
            best = None
            for gx in np.linspace(room.x0 + 0.45, room.x1 - 0.45, 9):
                for gy in np.linspace(room.y0 + 0.45, room.y1 - 0.45, 9):
                    if not _blocked_by_furniture(solid, room.id, gx, gy, 0.15):
                        dist = (gx - cx) ** 2 + (gy - cy) ** 2
                        if best is None or dist < best[0]:
                            best = (dist, float(gx), float(gy))
            if best is None:
                best = (0.0, cx, cy)
            new(room.floor, best[1], best[2], "room", room.id)
    for door in doors:
        p = shape.door_viewpoint_prob if door.kind == "door" else shape.opening_viewpoint_prob
        if any(rooms[r].type == STAIRWELL for r in door.rooms):
            p = 1.0
        if rng.random() < p:
            x, y = door.center
            new(door.floor, x, y, "doorway", door.rooms[0], door=door.id)
    for s in stairs:
        lower, upper = s.rooms
        rising = 1.0 if s.top[0] > s.foot[0] else -1.0
        run = abs(s.top[0] - s.foot[0])
        storey = floor_z[s.lower_floor + 1] - floor_z[s.lower_floor]
        chain = [new(s.lower_floor, s.foot[0] - rising * 0.55, s.foot[1], "room", lower, stair_end=s.id)]
        for k in range(1, STAIR_STEPS + 1):
            frac = k / (STAIR_STEPS + 1.0)
            rec = new(s.lower_floor, s.foot[0] + rising * run * frac, s.foot[1], "stairs", lower, stair=s.id)
            rec["z"] = floor_z[s.lower_floor] + storey * frac + rec["height"]
            chain.append(rec)
        chain.append(new(s.lower_floor + 1, s.top[0] + rising * 0.55, s.top[1], "room", upper, stair_end=s.id))
        s.viewpoints = [id(rec) for rec in chain]  # resolved to indices by the caller
    return vps


def build_edges(shape: HouseShape, positions: np.ndarray, floors: np.ndarray, kinds: list[str],
                 walls: list[Walls], stair_chains: list[list[int]]) -> set[tuple[int, int]]:
    edges: set[tuple[int, int]] = set()
    on_stairs = np.array([k == "stairs" for k in kinds])
    for f in range(len(walls)):
        idx = np.where((floors == f) & ~on_stairs)[0]
        m = len(idx)
        if m < 2:
            continue
        pts = positions[idx, :2]
        d2 = ((pts[:, None, :] - pts[None, :, :]) ** 2).sum(-1)
        ii, jj = np.triu_indices(m, 1)
        near = d2[ii, jj] <= shape.edge_range ** 2
        ii, jj = ii[near], jj[near]
        ok = walls[f].clear(pts[ii], pts[jj])
        cand = np.zeros((m, m), dtype=bool)
        cand[ii[ok], jj[ok]] = True
        cand |= cand.T
        keep = cand.copy()
        beta = shape.gabriel_beta
        for a in range(m):
            # witness c for edge (a, b): both legs candidates and shorter in the Gabriel sense
            legs = cand[a][:, None] & cand  # [c, b]
            shorter = (d2[a][:, None] + d2) < beta * d2[a][None, :]
            witnessed = (legs & shorter).any(axis=0)
            keep[a] &= ~witnessed
        keep &= keep.T
        for a, b in zip(*np.nonzero(np.triu(keep, 1))):
            edges.add((int(idx[a]), int(idx[b])))
    for chain in stair_chains:
        for a, b in zip(chain, chain[1:]):
            edges.add((min(a, b), max(a, b)))
    return edges


def components(n: int, edges: set[tuple[int, int]], members: list[int]) -> list[list[int]]:
    parent = list(range(n))

    def find(x: int) -> int:
        while parent[x] != x:
            parent[x] = parent[parent[x]]
            x = parent[x]
        return x

    for a, b in edges:
        parent[find(a)] = find(b)
    groups: dict[int, list[int]] = {}
    for v in members:
        groups.setdefault(find(v), []).append(v)
    return sorted(groups.values(), key=lambda g: (len(g), g[0]))
