"""The synthetic world keeps resembling the real graphs and R2R (needs ../shared/data)."""

from __future__ import annotations

import pytest

from dvvln.world import WorldConfig, build_world
from dvvln.world.stats import graph_stats, r2r_stats


@pytest.mark.realdata
def test_world_statistics_resemble_real_data(real_data, tmp_path):
    config = WorldConfig.default()
    config.houses, config.val_unseen_houses = 8, 0
    config.reverie_targets_per_house = config.rxr_paths_per_house = 0
    root = tmp_path / "world"
    build_world(root, 2, config)
    real_conn = real_data / "matterport" / "connectivity"
    real_g, synth_g = graph_stats(real_conn), graph_stats(root / "matterport" / "connectivity")
    assert synth_g["degree"]["mean"] == pytest.approx(real_g["degree"]["mean"], rel=0.15)
    assert synth_g["edge_length"]["mean"] == pytest.approx(real_g["edge_length"]["mean"], rel=0.15)
    assert synth_g["components_per_scan"]["max"] == 1
    real_r, synth_r = r2r_stats([real_data / "R2R" / "R2R_val_seen.json"]), r2r_stats([root / "R2R" / "R2R_train.json"])
    assert synth_r["distance"]["mean"] == pytest.approx(real_r["distance"]["mean"], rel=0.2)
    assert synth_r["instruction_words"]["mean"] == pytest.approx(real_r["instruction_words"]["mean"], rel=0.35)
    assert set(synth_r["path_viewpoints"]) <= {"4", "5", "6", "7"}
    assert synth_r["path_viewpoints"].get("4", 0) < 0.1
