"""The synthetic world: real schemas, sound graphs, true instructions, determinism."""

from __future__ import annotations

import hashlib
import json
import math
import re
from collections import deque
from pathlib import Path

import numpy as np
import pytest

from dvvln.env.graph import GraphStore, heading_elevation_between, wrap_angle
from dvvln.world import WorldConfig, build_world
from dvvln.world.episodes import FACING_HALF, FACING_RANGE
from dvvln.world.pathfacts import PASS_RANGE, STOP_RANGE
from dvvln.world.visibility import HFOV, IMAGE_H, IMAGE_W, VFOV

SEED = 11
HEX32 = re.compile(r"^[0-9a-f]{32}$")
SCAN11 = re.compile(r"^[0-9A-Za-z]{11}$")
SPLITS = ("train", "val_seen", "val_unseen")


@pytest.fixture(scope="module")
def world(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("world") / "tiny"
    build_world(root, SEED, WorldConfig.tiny())
    return root


def _json(path: Path):
    return json.loads(path.read_text())


def _scans(root: Path) -> list[str]:
    return (root / "matterport" / "connectivity" / "scans.txt").read_text().split()


def _scene(root: Path, scan: str) -> dict:
    return _json(root / "world" / "scenes" / f"{scan}.json")


def _positions(root: Path, scan: str) -> dict[str, np.ndarray]:
    records = _json(root / "matterport" / "connectivity" / f"{scan}_connectivity.json")
    return {r["image_id"]: np.array([r["pose"][3], r["pose"][7], r["pose"][11]]) for r in records}


def _tree_hash(root: Path) -> str:
    digest = hashlib.sha256()
    for path in sorted(p for p in root.rglob("*") if p.is_file()):
        digest.update(str(path.relative_to(root)).encode())
        digest.update(path.read_bytes())
    return digest.hexdigest()


# -- layout, manifest, ids -----------------------------------------------------------


def test_manifest_counts_match_files(world):
    manifest = _json(world / "manifest.json")
    assert manifest["generator"] == "dvvln.world" and manifest["seed"] == SEED
    assert manifest["noise"] == WorldConfig.tiny().noise and manifest["generator_version"]
    scans = _scans(world)
    assert sorted(scans) == manifest["scans"] == scans and len(scans) == 3
    assert manifest["files"]["connectivity"] == 3
    assert manifest["files"]["navcot_captions"] == manifest["files"]["reverie_bbox"] == manifest["totals"]["viewpoints"]
    assert len(list((world / "REVERIE" / "BBox").glob("*.json"))) == manifest["totals"]["viewpoints"]
    for split in SPLITS:
        r2r = _json(world / "R2R" / f"R2R_{split}.json")
        counts = manifest["splits"][split]
        assert counts["r2r_paths"] == len(r2r)
        assert counts["r2r_instructions"] == sum(len(r["instructions"]) for r in r2r)
        rxr = (world / "RxR" / f"rxr_{split}_guide.jsonl").read_text().splitlines()
        assert counts["rxr_instructions"] == len(rxr)
    assert manifest["splits"]["train"]["r2r_instructions"] >= 18  # "a few dozen episodes"
    assert not list(world.rglob("*.tmp"))
    probe = world.parent / "probe.txt"
    probe.write_text("")
    usual = probe.stat().st_mode & 0o777  # what the umask gives any new file (mkstemp would give 0600)
    assert all(p.stat().st_mode & 0o777 == usual for p in (world / "R2R").iterdir())
    unseen = set(manifest["splits"]["val_unseen"]["houses"])
    assert unseen and not unseen & set(manifest["splits"]["train"]["houses"])
    for split in ("train", "val_seen"):
        assert {r["scan"] for r in _json(world / "R2R" / f"R2R_{split}.json")} <= set(manifest["splits"]["train"]["houses"])
    assert {r["scan"] for r in _json(world / "R2R" / "R2R_val_unseen.json")} <= unseen


def test_connectivity_schema_and_ids(world):
    all_ids = set()
    scans = _scans(world)
    assert len(scans) == 3
    for scan in scans:
        assert SCAN11.match(scan)
        records = _json(world / "matterport" / "connectivity" / f"{scan}_connectivity.json")
        n = len(records)
        assert n > 0
        for r in records:
            assert set(r) == {"image_id", "pose", "included", "visible", "unobstructed", "height"}
            assert HEX32.match(r["image_id"]) and r["image_id"] not in all_ids
            all_ids.add(r["image_id"])
            assert len(r["pose"]) == 16 and all(isinstance(v, (int, float)) for v in r["pose"])
            rot = np.array(r["pose"]).reshape(4, 4)[:3, :3]
            assert np.allclose(rot @ rot.T, np.eye(3), atol=1e-4)  # a rotation, as in Matterport poses
            assert isinstance(r["included"], bool) and isinstance(r["height"], float)
            assert 1.3 < r["height"] < 1.7
            assert len(r["visible"]) == len(r["unobstructed"]) == n
            assert all(isinstance(v, bool) for v in r["visible"] + r["unobstructed"])
        assert any(not r["included"] for r in records) or n < 30


def test_graph_symmetric_connected_and_matterport_like(world):
    store = GraphStore(world / "matterport" / "connectivity")
    scans = _scans(world)
    assert len(scans) == 3
    for scan in scans:
        records = _json(world / "matterport" / "connectivity" / f"{scan}_connectivity.json")
        assert records
        unob = np.array([r["unobstructed"] for r in records])
        vis = np.array([r["visible"] for r in records])
        assert (unob == unob.T).all() and (vis == vis.T).all()
        assert not unob.diagonal().any()
        assert (vis | ~unob).all()  # every edge is also a line of sight
        graph = store.get(scan)
        assert len(graph) == sum(r["included"] for r in records)
        # connected over included viewpoints
        start = graph.viewpoints[0]
        seen, queue = {start}, deque([start])
        while queue:
            for nb in graph.neighbors(queue.popleft()):
                if nb not in seen:
                    seen.add(nb)
                    queue.append(nb)
        assert seen == set(graph.viewpoints)
        degrees = [len(graph.neighbors(v)) for v in graph.viewpoints]
        assert 2.5 <= np.mean(degrees) <= 6.0
        lengths = [graph.edge_length(a, b) for a in graph.viewpoints for b in graph.neighbors(a)]
        assert 0.3 < min(lengths) and max(lengths) < 7.5
        # camera z = floor height + ~1.5 m
        scene = _scene(world, scan)
        assert any(info["included"] and info["kind"] != "stairs" for info in scene["viewpoints"].values())
        for vp, info in scene["viewpoints"].items():
            if info["included"] and info["kind"] != "stairs":
                z = graph.position(vp)[2]
                assert abs(z - scene["floor_z"][info["floor"]] - 1.5) < 0.1


# -- episodes ------------------------------------------------------------------------


def test_r2r_schema_paths_are_shortest(world):
    store = GraphStore(world / "matterport" / "connectivity")
    total = 0
    for split in SPLITS:
        for rec in _json(world / "R2R" / f"R2R_{split}.json"):
            assert set(rec) == {"distance", "scan", "path_id", "path", "heading", "instructions"}
            assert isinstance(rec["path_id"], int) and isinstance(rec["heading"], float)
            assert 0.0 <= rec["heading"] < 2 * math.pi
            assert len(rec["instructions"]) == 3 and all(isinstance(t, str) and t for t in rec["instructions"])
            assert len(set(rec["instructions"])) == 3
            graph = store.get(rec["scan"])
            path = rec["path"]
            assert 4 <= len(path) <= 7
            assert all(graph.has_edge(a, b) for a, b in zip(path, path[1:]))
            assert graph.path_length(path) == pytest.approx(graph.distance(path[0], path[-1]), abs=1e-6)
            assert rec["distance"] == pytest.approx(graph.path_length(path), abs=0.006)
            total += 1
    assert total > 10


def test_reverie_target_in_final_bbox(world):
    store = GraphStore(world / "matterport" / "connectivity")
    count = 0
    for split in SPLITS:
        for rec in _json(world / "REVERIE" / f"REVERIE_{split}.json"):
            assert set(rec) == {"distance", "ix", "scan", "heading", "instructions_l", "path_id", "objId", "path",
                                "id", "instructions"}
            assert isinstance(rec["objId"], int) and rec["id"] == f"{rec['path_id']}_{rec['objId']}"
            graph = store.get(rec["scan"])
            assert all(graph.has_edge(a, b) for a, b in zip(rec["path"], rec["path"][1:]))
            goal = rec["path"][-1]
            bbox = _json(world / "REVERIE" / "BBox" / f"{rec['scan']}_{goal}.json")
            entry = bbox[goal][str(rec["objId"])]
            assert entry["visible_pos"], "the target must be in sight from the goal viewpoint"
            obj = _scene(world, rec["scan"])["objects"][rec["objId"]]
            assert entry["name"] == obj["name"].replace(" ", "#")
            for text in rec["instructions"]:
                assert obj["name"] in text.lower() or any(s in text.lower() for s in _synonyms(obj["name"]))
            count += 1
    assert count >= 3


def _synonyms(name: str) -> tuple[str, ...]:
    from dvvln.world.catalog import object_synonyms

    return object_synonyms(name)


def test_rxr_schema_and_language_filter(world):
    from dvvln.env.datasets import load_rxr

    languages = set()
    for split in SPLITS:
        path = world / "RxR" / f"rxr_{split}_guide.jsonl"
        lines = [json.loads(line) for line in path.read_text().splitlines()]
        for rec in lines:
            assert set(rec) == {"instruction_id", "path_id", "scan", "path", "heading", "instruction", "language"}
            assert isinstance(rec["instruction_id"], int) and isinstance(rec["path_id"], int)
            languages.add(rec["language"])
        english = load_rxr(path)
        assert len(english) == sum(r["language"] in ("en-US", "en-IN") for r in lines)
    assert "hi-IN" in languages and languages <= {"en-US", "en-IN", "hi-IN"}


# -- observations -------------------------------------------------------------------


def test_navgpt_and_navcot_files(world):
    scans = _scans(world)
    assert len(scans) == 3
    for scan in scans:
        conn = _json(world / "matterport" / "connectivity" / f"{scan}_connectivity.json")
        included = {r["image_id"] for r in conn if r["included"]}
        assert included
        obs = _json(world / "NavGPT" / "observations_list" / f"{scan}.json")
        summ = _json(world / "NavGPT" / "observations_list_summarized" / f"{scan}.json")
        objects = _json(world / "NavGPT" / "objects_list" / f"{scan}.json")
        assert set(obs) == set(summ) == set(objects) == included
        assert any(sector for vp in included for sector in objects[vp])  # the sector checks below run
        for vp in included:
            assert len(obs[vp]) == 8 and len(summ[vp]) == 8 and len(objects[vp]) == 8
            for text in obs[vp]:
                lines = text.split("\n")
                assert [line.split(":")[0] for line in lines] == ["down", "middle", "top"]
                assert all(len(line.split(": ", 1)[1]) > 3 for line in lines)
            assert all(s.endswith((".", "?")) and s[0].isupper() for s in summ[vp])
            for i, sector in enumerate(objects[vp]):
                for name, info in sector.items():
                    assert set(info) == {"heading", "distance"} and 0 < info["distance"] <= 3.0
                    assert i * 45 - 22.5 - 1e-6 <= info["heading"] <= i * 45 + 22.5 + 1e-6, (name, i, info)
            views = _json(world / "NavCoT" / "captions" / scan / vp / f"{scan}_{vp}.json")
            assert set(views) == {f"{scan}_{vp}_{ix}" for ix in range(36)}
            assert all(isinstance(v, str) and v for v in views.values())


def test_navigable_consistent_with_poses(world):
    store = GraphStore(world / "matterport" / "connectivity")
    scans = _scans(world)
    assert len(scans) == 3
    for scan in scans:
        graph = store.get(scan)
        nav = _json(world / "NavGPT" / "navigable" / f"{scan}_navigable.json")
        assert nav and set(nav) == set(graph.viewpoints)
        for vp, entry in nav.items():
            assert entry and set(entry) == set(graph.neighbors(vp))
            for nb, info in entry.items():
                heading, elevation = heading_elevation_between(graph.position(vp), graph.position(nb))
                assert info["heading"] == pytest.approx(heading, abs=1e-5)
                assert info["elevation"] == pytest.approx(elevation, abs=1e-5)
                assert info["distance"] == pytest.approx(graph.edge_length(vp, nb), abs=1e-5)
                step = math.radians(30)
                dh = heading - round(heading / step) * step
                de = elevation - min((-step, 0.0, step), key=lambda e: abs(elevation - e))
                assert info["ang_dis"] == pytest.approx(math.hypot(dh, de), abs=1e-5)


def _frustum_culls(rel: np.ndarray, heading: float, elevation: float) -> bool:
    """Standard box-vs-frustum rejection: all corners outside one side plane (or behind the camera)."""
    sh, ch, se, ce = math.sin(heading), math.cos(heading), math.sin(elevation), math.cos(elevation)
    forward = np.array([sh * ce, ch * ce, se])
    right = np.array([ch, -sh, 0.0])
    up = np.cross(right, forward)
    x, y, z = rel @ right, rel @ up, rel @ forward
    th, tv = math.tan(HFOV / 2), math.tan(VFOV / 2)
    outside = [z <= 0, x < -th * z, x > th * z, y < -tv * z, y > tv * z]
    return any(bool(side.all()) for side in outside)


def test_bbox_visible_pos_consistent_with_direction(world):
    checked = 0
    for scan in _scans(world):
        scene = _scene(world, scan)
        positions = _positions(world, scan)
        objects = scene["objects"]
        for vp, info in scene["viewpoints"].items():
            if not info["included"]:
                continue
            entry = _json(world / "REVERIE" / "BBox" / f"{scan}_{vp}.json")[vp]
            origin = positions[vp]
            for oid, box in entry.items():
                obj = objects[int(oid)]
                center = np.array(obj["center"])
                assert np.linalg.norm(center - origin) <= 3.0 + 1e-6
                assert len(box["visible_pos"]) == len(box["bbox2d"])
                half = np.array(obj["half"])
                corners = np.array([center + half * np.array([sx, sy, sz])
                                    for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)])
                inside = all(abs(origin[k] - center[k]) <= half[k] for k in (0, 1))
                for ix, (x, y, w, h) in zip(box["visible_pos"], box["bbox2d"]):
                    assert 0 <= ix < 36 and w >= 1 and h >= 1 and x >= 0 and y >= 0
                    assert x + w <= IMAGE_W and y + h <= IMAGE_H
                    if inside:
                        continue
                    view_h, view_e = math.radians((ix % 12) * 30), math.radians((ix // 12 - 1) * 30)
                    span = [wrap_angle(heading_elevation_between(origin, c)[0] - view_h) for c in corners]
                    straddles = min(span) < 0 < max(span) and max(span) - min(span) < math.pi
                    if view_e == 0.0:
                        # a level camera maps heading offsets straight to image columns
                        assert min(abs(a) for a in span) <= HFOV / 2 + 1e-3 or straddles, (scan, vp, oid, ix)
                    assert not _frustum_culls(corners - origin, view_h, view_e), (scan, vp, oid, ix)
                # conversely: a visible object straight ahead of a level view is listed in it
                if box["visible_pos"] and not inside:
                    h, e = heading_elevation_between(origin, center)
                    if abs(e) < math.radians(10):
                        ix = 12 + int(round(math.degrees(h) / 30)) % 12
                        if abs(wrap_angle(h - math.radians((ix % 12) * 30))) < math.radians(10):
                            assert ix in box["visible_pos"], (scan, vp, oid)
                checked += 1
    assert checked > 50


# -- instructions tell the truth ---------------------------------------------------------


def _path_rooms(scene: dict, vp: str) -> set[int]:
    return set(scene["viewpoints"][vp]["rooms"])


def _check_mentions(world: Path, scan: str, path: list[str], text: str, meta: dict, heading: float) -> int:
    from dvvln.env.observations import direction_phrase

    scene = _scene(world, scan)
    positions = _positions(world, scan)
    lowered = text.lower()
    checks = 0
    for m in meta["mentions"]:
        assert m["surface"].lower() in lowered, (m, text)
        vp = path[m["path_index"]]
        if m["kind"] == "object":
            obj = scene["objects"][m["id"]]
            assert obj["name"] == m["name"]
            assert obj["room"] in _path_rooms(scene, vp), (m, text)
            dist = np.hypot(*(np.array(obj["center"][:2]) - positions[vp][:2]))
            reach = dist - min(obj["half"][:2])
            if m["relation"] == "pass":
                assert reach <= PASS_RANGE + 1e-6 and 0 < m["path_index"] < len(path) - 1, (m, text)
            elif m["relation"] == "stop":
                assert reach <= STOP_RANGE + 1e-6 and m["path_index"] == len(path) - 1, (m, text)
            else:
                assert m["relation"] == "facing" and m["path_index"] == 0, (m, text)
                center = np.array(obj["center"])
                assert np.linalg.norm(center - positions[vp]) <= FACING_RANGE
                half = np.array(obj["half"])
                offsets = [wrap_angle(heading_elevation_between(positions[vp], center + half * np.array([sx, sy, 0]))[0]
                                      - heading) for sx in (-1, 1) for sy in (-1, 1)]
                assert min(abs(o) for o in offsets) <= FACING_HALF + 1e-6 or min(offsets) < 0 < max(offsets), (m, text)
        elif m["kind"] == "room":
            assert scene["rooms"][m["id"]]["type"] == m["name"]
            assert m["id"] in _path_rooms(scene, vp), (m, text)
        elif m["kind"] == "door":
            assert set(scene["doors"][m["id"]]["rooms"]) & _path_rooms(scene, vp), (m, text)
        elif m["kind"] == "stairs":
            z = [positions[v][2] for v in path]
            rise = z[m["path_index"]] - z[0] if m["direction"] == "up" else z[0] - z[m["path_index"]]
            assert rise > 1.0 or (m["direction"] == "up" and max(np.diff(z)) > 0.5) \
                or (m["direction"] == "down" and min(np.diff(z)) < -0.5), (m, text)
        checks += 1
    for t in meta["turns"]:
        assert t["surface"].lower() in lowered
        k = t["move"]
        h_next, e_next = heading_elevation_between(positions[path[k]], positions[path[k + 1]])
        h_prev = heading if k == 0 else heading_elevation_between(positions[path[k - 1]], positions[path[k]])[0]
        dh = wrap_angle(h_next - h_prev)
        assert dh == pytest.approx(t["dh"], abs=1e-3)
        expected = {"left": "turn left", "right": "turn right", "back": "go back", "forward": "go forward"}[t["category"]]
        assert direction_phrase(dh, e_next) == expected, (t, text)
        checks += 1
    return checks


def test_instructions_name_what_is_on_the_path(world):
    meta = _json(world / "world" / "episodes_meta.json")
    checks = 0
    styles = set()
    for split in SPLITS:
        for rec in _json(world / "R2R" / f"R2R_{split}.json"):
            info = meta["r2r"][str(rec["path_id"])]
            assert info["split"] == split and info["scan"] == rec["scan"]
            for text, m in zip(rec["instructions"], info["instructions"]):
                styles.add(m["style"])
                checks += _check_mentions(world, rec["scan"], rec["path"], text, m, rec["heading"])
        for rec in _json(world / "REVERIE" / f"REVERIE_{split}.json"):
            info = meta["reverie"][rec["id"]]
            for text, m in zip(rec["instructions_l"], info["instructions_l"]):
                checks += _check_mentions(world, rec["scan"], rec["path"], text, m, rec["heading"])
            for text, m in zip(rec["instructions"], info["instructions"]):
                obj_mention = [x for x in m["mentions"] if x["kind"] == "object"][0]
                assert obj_mention["id"] == rec["objId"] and obj_mention["surface"].lower() in text.lower()
        for line in (world / "RxR" / f"rxr_{split}_guide.jsonl").read_text().splitlines():
            rec = json.loads(line)
            m = meta["rxr"][str(rec["instruction_id"])]
            checks += _check_mentions(world, rec["scan"], rec["path"], rec["instruction"], m, rec["heading"])
    assert len(styles) >= 4, styles
    assert checks > 100


def test_instructions_vary(world):
    texts = [t for split in SPLITS for r in _json(world / "R2R" / f"R2R_{split}.json") for t in r["instructions"]]
    openings = {" ".join(t.split()[:2]).lower() for t in texts}
    assert len(set(texts)) == len(texts)
    assert len(openings) >= len(texts) // 4


# -- determinism, noise, errors -------------------------------------------------------


def test_same_seed_same_bytes_different_seed_differs(world, tmp_path):
    again = tmp_path / "again"
    build_world(again, SEED, WorldConfig.tiny())
    assert _tree_hash(again) == _tree_hash(world)
    other = tmp_path / "other"
    build_world(other, SEED + 1, WorldConfig.tiny())
    assert _tree_hash(other) != _tree_hash(world)
    assert set(_scans(other)).isdisjoint(_scans(world))


def test_noise_changes_captions_only(tmp_path):
    config = WorldConfig.tiny()
    config.houses, config.val_unseen_houses = 1, 0
    clean, noisy = tmp_path / "clean", tmp_path / "noisy"
    config.noise = 0.0
    build_world(clean, 3, config)
    config.noise = 1.0
    build_world(noisy, 3, config)
    scan = _scans(clean)[0]
    for rel in (f"matterport/connectivity/{scan}_connectivity.json", "R2R/R2R_train.json",
                f"NavGPT/objects_list/{scan}.json"):
        assert (clean / rel).read_bytes() == (noisy / rel).read_bytes()
    from dvvln.world.catalog import GENERIC_CAPTIONS

    def generic_share(root: Path) -> float:
        obs = _json(root / "NavGPT" / "observations_list" / f"{scan}.json")
        lines = [line.split(": ", 1)[1] for sectors in obs.values() for s in sectors for line in s.split("\n")]
        return sum(line in GENERIC_CAPTIONS for line in lines) / len(lines)

    assert generic_share(clean) == 0.0
    assert generic_share(noisy) > 0.1


def test_bad_config_and_overwrite_are_refused(tmp_path):
    config = WorldConfig.tiny()
    config.noise = 1.5
    with pytest.raises(ValueError, match="noise"):
        build_world(tmp_path / "w", 0, config)
    stranger = tmp_path / "not_a_world"
    stranger.mkdir()
    (stranger / "notes.txt").write_text("keep me")
    with pytest.raises(FileExistsError, match="refusing"):
        build_world(stranger, 0, WorldConfig.tiny())
    assert (stranger / "notes.txt").read_text() == "keep me"
    with pytest.raises(ValueError, match="size"):
        WorldConfig.preset("huge")


# -- the env layer reads it unchanged ---------------------------------------------------


def test_env_loaders_and_oracle_read_the_world(world):
    from dvvln.env import data_root as layout
    from dvvln.env.agents import make_agent, run_agent
    from dvvln.env.captions import NavCoTCaptions, NavGPTCaptions, NavGPTObjects
    from dvvln.env.datasets import load_episodes
    from dvvln.env.nav_env import NavEnv
    from dvvln.env.objects import BBoxIndex
    from dvvln.env.observations import ObservationBuilder

    store = GraphStore(layout.connectivity_dir(world))
    assert store.scans() == _scans(world)
    bbox = BBoxIndex(layout.bbox_dir(world))
    for dataset in ("r2r", "reverie", "rxr"):
        for split in SPLITS:
            episodes = load_episodes(world, dataset, split)
            for e in episodes:
                graph = store.get(e.scan)
                assert e.start_viewpoint in graph and e.goal_viewpoint in graph
                if dataset == "reverie":
                    assert bbox.holds(e.scan, e.goal_viewpoint, e.target_object_id)
    sources = [NavGPTCaptions(world, summarized=True), NavGPTCaptions(world, summarized=False), NavCoTCaptions(world)]
    objects, named = NavGPTObjects(world), 0
    episodes = load_episodes(world, "r2r", "val_unseen")
    for e in episodes:
        graph = store.get(e.scan)
        objects.check(e.scan)
        for nb in graph.neighbors(e.start_viewpoint):
            heading, elevation = graph.heading_elevation(e.start_viewpoint, nb)
            for source in sources:
                assert source.caption(e.scan, e.start_viewpoint, heading, elevation)
            named += bool(objects.objects(e.scan, e.start_viewpoint, heading))
    assert named > 0
    observer = ObservationBuilder(NavGPTCaptions(world))
    env = NavEnv(episodes, store, observer)
    trajectories = run_agent(env, make_agent("oracle"))
    for e in episodes:
        visited = [step[0] for step in trajectories[e.episode_id]]
        assert visited[-1] == e.goal_viewpoint


def test_clean_captions_name_objects_in_that_direction(tmp_path):
    from dvvln.world.catalog import OBJECTS

    config = WorldConfig.tiny()
    config.houses, config.val_unseen_houses, config.noise = 1, 0, 0.0
    root = tmp_path / "clean"
    build_world(root, 21, config)
    scan = _scans(root)[0]
    scene = _scene(root, scan)
    positions = _positions(root, scan)
    names = sorted(OBJECTS, key=len, reverse=True)
    checked = 0
    for vp, info in scene["viewpoints"].items():
        if not info["included"]:
            continue
        views = _json(root / "NavCoT" / "captions" / scan / vp / f"{scan}_{vp}.json")
        origin = positions[vp]
        for key, caption in views.items():
            ix = int(key.rsplit("_", 1)[1])
            view_h = math.radians((ix % 12) * 30)
            text = caption
            for name in names:
                if not re.search(rf"\b{re.escape(name)}\b", text):
                    continue
                text = re.sub(rf"\b{re.escape(name)}\b", " ", text)
                ok = False
                for obj in scene["objects"]:
                    if obj["name"] != name or obj["floor"] not in (info["floor"], info["floor"] + 1):
                        continue
                    center, half = np.array(obj["center"]), np.array(obj["half"])
                    if np.hypot(*(center[:2] - origin[:2])) > 7.5 + 1e-6:
                        continue
                    offs = [wrap_angle(heading_elevation_between(origin, center + half * np.array([sx, sy, 0]))[0] - view_h)
                            for sx in (-1, 1) for sy in (-1, 1)]
                    inside = all(abs(origin[k] - center[k]) <= half[k] for k in (0, 1))
                    if inside or min(abs(o) for o in offs) <= math.radians(30) + 1e-6 or min(offs) < 0 < max(offs):
                        ok = True
                        break
                assert ok, (vp, key, caption, name)
                checked += 1
    assert checked > 100
