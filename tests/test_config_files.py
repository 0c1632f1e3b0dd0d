"""Config files that a full disk or a killed copy leaves behind are errors, never silent defaults."""

from __future__ import annotations

import math

import pytest

from labelgen.config import END_MARKER, HEADER, ConfigError, dump_toml, load_config


def test_a_file_labelgen_wrote_round_trips(tmp_path):
    cfg = load_config(None)
    path = tmp_path / "config.toml"
    path.write_text(dump_toml(cfg.to_dict()))
    assert path.read_text().startswith(HEADER) and path.read_text().rstrip().endswith(END_MARKER)
    assert load_config(path).to_dict() == cfg.to_dict()


def test_an_empty_config_file_is_an_error_naming_it(tmp_path):
    path = tmp_path / "calibrated.toml"
    path.write_text("")
    with pytest.raises(ConfigError, match=r"calibrated\.toml: config file is empty"):
        load_config(path)


def test_a_cut_off_config_file_is_an_error_naming_it(tmp_path):
    text = dump_toml({"filter": {"nuscenes": {"abs_rel_max": 0.25, "delta1_min": 0.6}}})
    path = tmp_path / "calibrated.toml"
    # Cut after the first threshold: valid TOML, but the rest (and the end marker) is missing.
    path.write_text(text[: text.index("delta1_min")])
    with pytest.raises(ConfigError, match="cut off"):
        load_config(path)


def test_a_hand_written_file_needs_no_markers(tmp_path):
    path = tmp_path / "mine.toml"
    path.write_text("[filter.nuscenes]\nabs_rel_max = 0.3\n")
    assert load_config(path).filter["nuscenes"]["abs_rel_max"] == 0.3


@pytest.mark.parametrize(
    "text, key",
    [
        ("[projection]\nmin_depth_m = nan\n", "projection.min_depth_m"),
        ("[projection]\nsee_through_rel = -1\n", "projection.see_through_rel"),
        ("[projection]\nsee_through_abs_m = inf\n", "projection.see_through_abs_m"),
    ],
)
def test_nonsense_projection_values_are_refused_naming_the_key(tmp_path, text, key):
    path = tmp_path / "c.toml"
    path.write_text(text)
    with pytest.raises(ConfigError, match=key.replace(".", r"\.")):
        load_config(path)
    assert not math.isnan(load_config(None).projection.min_depth_m)
