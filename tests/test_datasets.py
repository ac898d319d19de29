import gzip
import json

import pytest

from dvvln.env.datasets import load_annotations, load_episodes, load_reverie, load_rxr
from dvvln.env.errors import DataFormatError


def test_r2r_one_episode_per_instruction(line_world):
    episodes = load_episodes(line_world, "r2r", "val_seen")
    assert [e.episode_id for e in episodes] == ["7_0", "7_1", "7_2", "8_0", "8_1", "8_2"]
    first = episodes[0]
    assert first.start_viewpoint == "A" and first.goal_viewpoint == "D" and first.max_steps == 15
    assert first.instruction.startswith("Walk straight")


def test_annotations_override(line_world, tmp_path):
    other = tmp_path / "mine.json"
    other.write_text(json.dumps([{"scan": "scanA", "path_id": 1, "path": ["A", "B"], "heading": 0, "instructions": ["go"]}]))
    episodes = load_episodes(line_world, "r2r", "val_seen", annotations=other)
    assert [e.episode_id for e in episodes] == ["1_0"]


RXR = [
    {"instruction_id": 11, "path_id": 3, "scan": "scanA", "path": ["A", "B", "C"], "heading": 1.0,
     "instruction": "Walk ahead through the hall.", "language": "en-US"},
    {"instruction_id": 12, "path_id": 3, "scan": "scanA", "path": ["A", "B", "C"], "heading": 1.0,
     "instruction": "seedhe chalo aur ruk jao", "language": "hi-IN"},
    {"instruction_id": 13, "path_id": 4, "scan": "scanA", "path": ["E", "B"], "heading": 0.5,
     "instruction": "Go to the hall.", "language": "en-IN"},
]


@pytest.mark.parametrize("compressed", [False, True])
def test_rxr_english_filter(tmp_path, compressed):
    text = "".join(json.dumps(r) + "\n" for r in RXR)
    path = tmp_path / ("rxr_val_seen_guide.jsonl" + (".gz" if compressed else ""))
    if compressed:
        with gzip.open(path, "wt") as handle:
            handle.write(text)
    else:
        path.write_text(text)
    episodes = load_rxr(path)
    assert [e.episode_id for e in episodes] == ["3_11", "4_13"]
    assert episodes[0].max_steps == 20 and episodes[1].language == "en-IN"
    assert len(load_rxr(path, languages=None)) == 3


def test_rxr_bad_line_names_line(tmp_path):
    path = tmp_path / "rxr.jsonl"
    path.write_text(json.dumps(RXR[0]) + "\n" + json.dumps({**RXR[2], "path": "oops"}) + "\n")
    with pytest.raises(DataFormatError, match=r"line 2.*'path'"):
        load_rxr(path)


def test_reverie_ids_and_target(tmp_path):
    path = tmp_path / "REVERIE_val_seen.json"
    path.write_text(json.dumps([
        {"id": "5_66", "objId": 66, "path_id": 5, "scan": "scanA", "path": ["A", "B"], "heading": 0.1,
         "instructions": ["Go to the hall and touch the lamp", "Find the lamp"]},
    ]))
    episodes = load_reverie(path)
    assert [e.episode_id for e in episodes] == ["5_66_0", "5_66_1"]
    assert episodes[0].target_object_id == "66"


@pytest.mark.parametrize(
    "record, field",
    [
        ({"path_id": 1, "path": ["A"], "heading": 0, "instructions": ["x"]}, "scan"),
        ({"scan": "s", "path_id": 1, "path": [], "heading": 0, "instructions": ["x"]}, "path"),
        ({"scan": "s", "path_id": 1, "path": ["A"], "heading": "north", "instructions": ["x"]}, "heading"),
        ({"scan": "s", "path_id": 1, "path": ["A"], "heading": 0, "instructions": [3]}, "instructions[0]"),
    ],
)
def test_malformed_r2r_names_file_record_field(tmp_path, record, field):
    path = tmp_path / "R2R_bad.json"
    path.write_text(json.dumps([record]))
    with pytest.raises(DataFormatError) as error:
        load_annotations(path, "r2r")
    message = str(error.value)
    assert str(path) in message and f"'{field}'" in message and "record 1" in message


def test_duplicate_ids_rejected(tmp_path):
    path = tmp_path / "R2R_dup.json"
    record = {"scan": "s", "path_id": 1, "path": ["A"], "heading": 0, "instructions": ["x"]}
    path.write_text(json.dumps([record, record]))
    with pytest.raises(DataFormatError, match="duplicate episode id"):
        load_annotations(path, "r2r")


def test_unknown_split_is_clear(line_world):
    with pytest.raises(FileNotFoundError, match="R2R_nope.json"):
        load_episodes(line_world, "r2r", "nope")


def test_scan_disjoint_holdout_split_is_cut_from_train_by_house(tmp_path):
    import json

    import pytest

    from dvvln.env.datasets import HOLDOUT_SCANS, load_episodes
    from dvvln.env.errors import DataFormatError

    (tmp_path / "R2R").mkdir()
    records = [{"scan": scan, "path_id": i, "path": ["a", "b"], "heading": 0.0, "distance": 2.0,
                "instructions": ["go", "walk"]} for i, scan in enumerate([HOLDOUT_SCANS[1], "otherScan01", HOLDOUT_SCANS[4]])]
    (tmp_path / "R2R" / "R2R_train.json").write_text(json.dumps(records))
    holdout = load_episodes(tmp_path, "r2r", "train-holdout")
    rest = load_episodes(tmp_path, "r2r", "train-rest")
    assert {e.scan for e in holdout} == {HOLDOUT_SCANS[1], HOLDOUT_SCANS[4]} and len(holdout) == 4
    assert {e.scan for e in rest} == {"otherScan01"} and len(rest) == 2
    (tmp_path / "R2R" / "R2R_train.json").write_text(json.dumps(records[1:2]))
    with pytest.raises(DataFormatError, match="none of the holdout scans"):
        load_episodes(tmp_path, "r2r", "train-holdout")


@pytest.mark.realdata
def test_the_holdout_houses_of_real_r2r_train(real_data):
    from dvvln.env.datasets import HOLDOUT_SCANS, load_episodes

    train = load_episodes(real_data, "r2r", "train")
    holdout = load_episodes(real_data, "r2r", "train-holdout")
    rest = load_episodes(real_data, "r2r", "train-rest")
    assert len(holdout) == 1654 and {e.scan for e in holdout} == set(HOLDOUT_SCANS)
    assert not {e.scan for e in rest} & set(HOLDOUT_SCANS) and len(rest) + len(holdout) == len(train)
