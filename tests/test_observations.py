import json
import math

import pytest

from dvvln.env.captions import MISSING_CAPTION, NavCoTCaptions, NavGPTCaptions, sector_index
from dvvln.env.graph import GraphStore
from dvvln.env.observations import ObservationBuilder, direction_phrase, forward_letter, option_index, option_letter

D = math.radians


@pytest.mark.parametrize(
    "dh, de, expected",
    [
        (0.0, 0.0, "go forward"),
        (D(30.0), 0.0, "go forward"),
        (-D(30.0), 0.0, "go forward"),
        (D(30.01), 0.0, "turn right"),
        (-D(30.01), 0.0, "turn left"),
        (D(90.0), 0.0, "turn right"),
        (-D(90.0), 0.0, "turn left"),
        (D(90.01), 0.0, "go back"),
        (-D(90.01), 0.0, "go back"),
        (D(180.0), 0.0, "go back"),
        (D(350.0), 0.0, "go forward"),  # wraps to -10 degrees
        (D(200.0), 0.0, "go back"),
        (D(270.0), 0.0, "turn left"),  # wraps to -90
        (0.0, D(15.0), "go forward"),
        (0.0, D(15.01), "go up"),
        (D(170.0), -D(15.01), "go down"),
        (D(100.0), -D(15.0), "go back"),
    ],
)
def test_direction_thresholds(dh, de, expected):
    assert direction_phrase(dh, de) == expected


def test_sector_index_centred():
    assert sector_index(D(22.4), 8) == 0
    assert sector_index(D(22.6), 8) == 1
    assert sector_index(D(-22.4), 8) == 0
    assert sector_index(D(337.6), 8) == 0
    assert sector_index(D(15.1), 12) == 1


def test_option_letters():
    assert [option_letter(i) for i in (0, 1, 25, 26, 27)] == ["A", "B", "Z", "AA", "AB"]
    assert [option_index(option_letter(i)) for i in range(0, 60)] == list(range(0, 60))
    for bad in ("", "a", "AAA", "B.", "1"):
        with pytest.raises(ValueError, match="not an option letter"):
            option_index(bad)


def _navgpt(root, scan, captions):
    folder = root / "NavGPT" / "observations_list_summarized"
    folder.mkdir(parents=True, exist_ok=True)
    (folder / f"{scan}.json").write_text(json.dumps(captions))
    full = root / "NavGPT" / "observations_list"
    full.mkdir(parents=True, exist_ok=True)
    (full / f"{scan}.json").write_text(
        json.dumps({vp: [f"down: floor {i}\nmiddle: {c}\ntop: ceiling {i}" for i, c in enumerate(v)] for vp, v in captions.items()})
    )


def test_observation_options_navgpt(line_world):
    sectors = [f"sector {i} view." for i in range(8)]
    _navgpt(line_world, "scanA", {"B": sectors})
    graph = GraphStore(line_world / "matterport" / "connectivity").get("scanA")
    builder = ObservationBuilder(NavGPTCaptions(line_world))
    # at B facing north (+y): C ahead, A behind, E to the right (east)
    obs = builder.observe(graph, "B", heading=0.0)
    texts = [o.text for o in obs.options]
    assert texts[0] == "A. stop"
    assert texts[1:] == ["B. go forward to <sector 0 view>", "C. turn right to <sector 2 view>", "D. go back to <sector 4 view>"]
    assert obs.text().startswith("[A. stop, B. go forward")
    assert obs.missing_captions == 0
    # facing east the same neighbours read differently
    obs = builder.observe(graph, "B", heading=math.pi / 2)
    assert [o.action_text for o in obs.options[1:]] == [
        "turn left to <sector 0 view>", "go forward to <sector 2 view>", "turn right to <sector 4 view>",
    ]
    full = ObservationBuilder(NavGPTCaptions(line_world, summarized=False)).observe(graph, "B", 0.0)
    assert full.options[1].caption == "sector 0 view"


def test_straight_first_letters_the_move_closest_to_the_heading_b(line_world):
    _navgpt(line_world, "scanA", {"B": [f"sector {i} view." for i in range(8)]})
    graph = GraphStore(line_world / "matterport" / "connectivity").get("scanA")
    # at B facing east: E ahead, C to the left (-90 deg), A to the right (+90 deg)
    left_to_right = ObservationBuilder(NavGPTCaptions(line_world)).observe(graph, "B", heading=math.pi / 2)
    straight = ObservationBuilder(NavGPTCaptions(line_world), order="straight-first").observe(graph, "B", heading=math.pi / 2)
    assert [o.viewpoint for o in left_to_right.options] == [None, "C", "E", "A"]
    # smallest turn first; the two 90-degree turns tie on size and go left before right
    assert [o.viewpoint for o in straight.options] == [None, "E", "C", "A"]
    assert [o.text for o in straight.options] == [
        "A. stop", "B. go forward to <sector 2 view>", "C. turn left to <sector 0 view>", "D. turn right to <sector 4 view>",
    ]
    assert (left_to_right.order, straight.order) == ("left-to-right", "straight-first")
    # the same moves with the same words, only lettered differently
    assert sorted(o.action_text for o in straight.options) == sorted(o.action_text for o in left_to_right.options)
    with pytest.raises(ValueError, match="unknown option order 'nearest'"):
        ObservationBuilder(NavGPTCaptions(line_world), order="nearest")


def test_shuffled_letters_are_a_permutation_fixed_by_the_state(line_world):
    _navgpt(line_world, "scanA", {"B": [f"sector {i} view." for i in range(8)]})
    graph = GraphStore(line_world / "matterport" / "connectivity").get("scanA")
    straight = ObservationBuilder(NavGPTCaptions(line_world), order="straight-first")
    shuffled = ObservationBuilder(NavGPTCaptions(line_world), order="shuffled")
    again = ObservationBuilder(NavGPTCaptions(line_world), order="shuffled")
    lettering, forward_is_b = set(), 0
    headings = [k * 2 * math.pi / 48 for k in range(48)]
    for heading in headings:
        obs = shuffled.observe(graph, "B", heading=heading)
        assert obs.order == "shuffled" and obs.options[0].text == "A. stop"
        # the same state letters the same way in another builder (no global random state)
        assert [o.text for o in obs.options] == [o.text for o in again.observe(graph, "B", heading=heading).options]
        reference = straight.observe(graph, "B", heading=heading)
        assert sorted(o.action_text for o in obs.options) == sorted(o.action_text for o in reference.options)
        assert [o.letter for o in obs.options] == ["A", "B", "C", "D"]
        lettering.add(tuple(o.viewpoint for o in obs.options))
        forward_is_b += forward_letter(obs) == "B"
    # headings change the permutation, and B is not the forward move's letter by rule
    assert len(lettering) >= 4
    assert 4 <= forward_is_b <= 32


def test_every_named_draw_keeps_the_seed_its_measured_runs_used():
    """env.seeds is the one place a text becomes a seed; each caller's text, byte order
    and width are pinned here, since a change would silently re-draw what the docs measured."""
    from dvvln.env.agents import episode_seed
    from dvvln.env.observations import shuffle_key
    from dvvln.env.seeds import derive_seed, digest_seed
    from dvvln.llm.base import prompt_seed

    assert derive_seed(0, "tfv", 1) == 6126885097751144888 and derive_seed(7, "mev") == 4968661204368155978
    assert shuffle_key("V2XKFyX4ASd", "4914bb5db5db465dbba150bcb124bcf9", -2.35619) == 12320356058686810992
    assert shuffle_key("s", "v", 0.0) == 17545193973536599133 == shuffle_key("s", "v", 0.00004)  # heading to 1e-4
    assert episode_seed(3, "4920_0") == 7769454054107569774 and digest_seed("x:1") == 7947864415225804811
    assert prompt_seed(5, "Navigate é", 2) == 7944846542883439865
    assert derive_seed(3, "4920_0") == episode_seed(3, "4920_0") & ((1 << 63) - 1)  # the same text, 63 bits
    assert max(derive_seed(s, "x") for s in range(200)) < 1 << 63 <= max(digest_seed(str(s)) for s in range(200))


def test_missing_captions_are_counted(line_world):
    _navgpt(line_world, "scanA", {"B": [f"s{i}" for i in range(8)]})
    graph = GraphStore(line_world / "matterport" / "connectivity").get("scanA")
    builder = ObservationBuilder(NavGPTCaptions(line_world))
    obs = builder.observe(graph, "C", 0.0)  # C has no captions at all
    assert obs.missing_captions == 2
    assert all(o.caption == MISSING_CAPTION and o.caption_missing for o in obs.options[1:])
    assert builder.counts["missing_captions"] == 2


def test_navcot_36_view_layout(line_world):
    scan, vp = "scanA", "B"
    folder = line_world / "NavCoT" / "captions" / scan / vp
    folder.mkdir(parents=True)
    views = {f"{scan}_{vp}_{ix}": f"view {ix}" for ix in range(36)}
    (folder / f"{scan}_{vp}.json").write_text(json.dumps(views))
    graph = GraphStore(line_world / "matterport" / "connectivity").get(scan)
    obs = ObservationBuilder(NavCoTCaptions(line_world)).observe(graph, vp, 0.0)
    # level row is 12..23: north -> 12, east (90 deg) -> 15, south -> 18
    assert [o.caption for o in obs.options[1:]] == ["view 12", "view 15", "view 18"]
    assert NavCoTCaptions.view_index(0.0, D(-30)) == 0
    assert NavCoTCaptions.view_index(D(330), D(30)) == 35


def test_captions_are_shortened_consistently(line_world):
    _navgpt(line_world, "scanA", {"B": [f"a long caption number {i} with many words, too many to keep." for i in range(8)]})
    graph = GraphStore(line_world / "matterport" / "connectivity").get("scanA")
    obs = ObservationBuilder(NavGPTCaptions(line_world), max_caption_words=4).observe(graph, "B", 0.0)
    assert obs.options[1].caption == "a long caption number"
    whole = ObservationBuilder(NavGPTCaptions(line_world)).observe(graph, "B", 0.0)
    assert whole.options[1].caption == "a long caption number 0 with many words, too many to keep"


def test_captions_cannot_read_as_option_letters():
    """A caption "A bedroom ..." after "go back to" used to read like option A."""
    from dvvln.env.captions import _clean_caption
    from dvvln.env.observations import Option

    assert _clean_caption("A bedroom with a bed.") == "a bedroom with a bed"
    assert _clean_caption("TV on a wall") == "TV on a wall"
    assert _clean_caption("  An  office ") == "an office"
    option = Option(letter="D", viewpoint="x", direction="go back", caption=_clean_caption("A bedroom"))
    assert option.text == "D. go back to <a bedroom>"
