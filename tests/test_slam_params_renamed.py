"""Renamed SLAM parameters: the new name is the one written, the old one is still read."""

from vizloc.slam.params import config_from_mapping, config_to_dict


def test_the_old_ess_threshold_name_is_read_and_the_new_one_written() -> None:
    cfg = config_from_mapping({"resample_ess_ratio": 0.25})
    assert cfg.resample_ess_fraction == 0.25
    assert config_to_dict(cfg)["resample_ess_fraction"] == 0.25
    assert "resample_ess_ratio" not in config_to_dict(cfg)
