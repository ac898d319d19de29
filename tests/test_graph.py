import math

import numpy as np
import pytest

from dvvln.env.errors import DataFormatError
from dvvln.env.graph import GraphStore, load_connectivity, wrap_angle
from tests.conftest import LINE_EDGES, LINE_NODES, write_connectivity


def test_edges_need_both_unobstructed_and_included(tmp_path):
    nodes = dict(LINE_NODES, X=(5.0, 5.0, 1.5))
    write_connectivity(tmp_path, "s", nodes, LINE_EDGES + [("D", "X")], excluded={"X"})
    graph = load_connectivity(tmp_path / "s_connectivity.json")
    assert "X" not in graph
    assert sorted(graph.neighbors("B")) == ["A", "C", "E"]
    assert graph.has_edge("A", "B") and not graph.has_edge("A", "C")
    assert graph.edge_count() == 4


def test_shortest_paths_and_distances(line_world):
    store = GraphStore(line_world / "matterport" / "connectivity")
    graph = store.get("scanA")
    assert store.get("scanA") is graph  # cached
    assert graph.distance("A", "D") == pytest.approx(6.0)
    assert graph.distance("E", "D") == pytest.approx(6.0)
    assert graph.shortest_path("E", "D") == ["E", "B", "C", "D"]
    assert graph.shortest_path("C", "C") == ["C"]
    assert graph.path_length(["A", "B", "E"]) == pytest.approx(4.0)


def test_heading_convention_clockwise_from_plus_y(line_world):
    graph = GraphStore(line_world / "matterport" / "connectivity").get("scanA")
    heading, elevation = graph.heading_elevation("A", "B")  # +y
    assert heading == pytest.approx(0.0) and elevation == pytest.approx(0.0)
    heading, _ = graph.heading_elevation("B", "E")  # +x is clockwise from +y: east
    assert heading == pytest.approx(math.pi / 2)
    heading, _ = graph.heading_elevation("E", "B")
    assert heading == pytest.approx(3 * math.pi / 2)


def test_wrap_angle_range():
    for value in np.linspace(-10, 10, 201):
        wrapped = wrap_angle(value)
        assert -math.pi < wrapped <= math.pi
        assert math.isclose(math.cos(wrapped), math.cos(value), abs_tol=1e-9)
    assert wrap_angle(math.pi) == pytest.approx(math.pi)
    assert wrap_angle(-math.pi) == pytest.approx(math.pi)


def test_malformed_connectivity_names_file_record_field(tmp_path):
    path = tmp_path / "bad_connectivity.json"
    path.write_text('[{"image_id": "v1", "pose": [0, 1], "included": true, "unobstructed": [false]}]')
    with pytest.raises(DataFormatError) as error:
        load_connectivity(path)
    message = str(error.value)
    assert str(path) in message and "v1" in message and "pose" in message


def test_missing_scan_is_clear(line_world):
    store = GraphStore(line_world / "matterport" / "connectivity")
    with pytest.raises(FileNotFoundError, match="nope"):
        store.get("nope")
    assert store.scans() == ["scanA"]
