"""Config loading, validation and hashing."""

from __future__ import annotations

import pytest

from labelgen.config import Config, ConfigError, dump_toml, label_hash, load_config, verdict_hash


def test_defaults_load_without_a_file():
    cfg = load_config(None)
    assert cfg.projection.min_depth_m == 1.0
    assert cfg.align.method == "roe_robust"  # the default resists far-depth outliers; "roe" is selectable


def test_user_file_overrides_only_given_keys(tmp_path):
    p = tmp_path / "c.toml"
    p.write_text("[projection]\nmin_depth_m = 2\n[align]\nmethod = 'least_squares'\n")
    cfg = load_config(p)
    assert cfg.projection.min_depth_m == 2.0
    assert cfg.align.method == "least_squares"
    assert cfg.projection.see_through_window_px == 7


@pytest.mark.parametrize(
    "text, key",
    [
        ("[projection]\nmin_depthm = 1\n", "projection.min_depthm"),
        ("[projektion]\nx = 1\n", "projektion"),
        ("[model]\nbatch_size = 'four'\n", "model.batch_size"),
        ("[align]\nmethod = 'magic'\n", "align.method"),
        ("[projection]\nsee_through_window_px = 4\n", "see_through_window_px"),
    ],
)
def test_bad_config_is_an_error_naming_the_key(tmp_path, text, key):
    p = tmp_path / "bad.toml"
    p.write_text(text)
    with pytest.raises(ConfigError) as info:
        load_config(p)
    assert key in str(info.value)
    assert str(p) in str(info.value)


def test_label_hash_changes_with_label_settings_and_model_but_not_with_thresholds():
    a = Config()
    b = Config()
    model = {"backend": "onnx", "sha256": "x"}
    assert label_hash(a, model, {}) == label_hash(b, model, {})
    b.projection.min_depth_m = 1.5
    assert label_hash(a, model, {}) != label_hash(b, model, {})
    assert label_hash(a, model, {}) != label_hash(a, {"backend": "onnx", "sha256": "y"}, {})
    c = Config()
    c.align.trunc = 1.0
    assert label_hash(a, model, {}) != label_hash(c, model, {})
    d = Config()
    d.filter = {"nuscenes": {"abs_rel_max": 0.1}}
    d.model.batch_size = 17  # how the work is batched does not change the labels
    d.output.row_group_rows = 5
    assert label_hash(a, model, {}) == label_hash(d, model, {})
    assert label_hash(a, model, {"dataset": "nuscenes"}) != label_hash(a, model, {"dataset": "kitti"})


def test_verdict_hash_changes_with_thresholds_and_rules_only():
    t = {"abs_rel_max": 0.2, "delta1_min": 0.5}
    assert verdict_hash(t, {"rules": ["a"]}) == verdict_hash(dict(reversed(t.items())), {"rules": ["a"]})
    assert verdict_hash(t, {"rules": ["a"]}) != verdict_hash({**t, "abs_rel_max": 0.3}, {"rules": ["a"]})
    assert verdict_hash(t, {"rules": ["a"]}) != verdict_hash(t, {"rules": ["a", "b"]})


def test_dumped_toml_loads_back_to_the_same_config(tmp_path):
    cfg = load_config(None)
    cfg.align.trunc = 0.25
    cfg.lidar.sweeps = 3
    p = tmp_path / "round.toml"
    p.write_text(dump_toml(cfg.to_dict()))
    assert load_config(p).to_dict() == cfg.to_dict()
