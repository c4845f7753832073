"""Config files: TOML nested like the config dataclasses, errors naming the key, the defaults."""

from __future__ import annotations

import tomllib
from pathlib import Path

import pytest

from vizloc.cli.main import main
from vizloc.configs import apply_mapping
from vizloc.errors import ConfigError
from vizloc.route.configfile import defaults_toml, load_section
from vizloc.route.engine import LocalizeConfig
from vizloc.route.keyframes import MapBuildConfig


def test_the_printed_defaults_read_back_as_the_defaults(capsys):
    assert main(["config", "--defaults"]) == 0
    text = capsys.readouterr().out
    assert text == defaults_toml()
    doc = tomllib.loads(text)
    assert apply_mapping(LocalizeConfig(), doc["localize"]) == LocalizeConfig()
    assert apply_mapping(MapBuildConfig(), doc["map"]) == MapBuildConfig()


def test_a_file_sets_nested_fields_and_keeps_the_other_defaults(tmp_path):
    p = tmp_path / "c.toml"
    p.write_text('[localize]\nscorer = "edge-ncc"\n[localize.filter]\nparticles = 500\n')
    cfg = load_section(p, "localize", LocalizeConfig())
    assert cfg.scorer == "edge-ncc" and cfg.filter.n_particles == 500
    assert cfg.filter.likelihood_lambda == LocalizeConfig().filter.likelihood_lambda
    assert load_section(p, "map", MapBuildConfig()) == MapBuildConfig()


@pytest.mark.parametrize(
    ("text", "key"),
    [
        ("[localize]\nscorr = 1\n", "localize.scorr"),
        ("[localize.filter]\nparticle = 5\n", "localize.filter.particle"),
        ("[localize.filter]\nparticles = 2.5\n", "localize.filter.n_particles"),
        ('[localize.filter]\nlikelihood_lambda = "x"\n', "localize.filter.likelihood_lambda"),
        ("[localize.filter]\nparticles = 3\n", "localize.filter.n_particles"),
        ("[localize]\nstride = 0\n", "localize.stride"),
        ('[localize]\nscorer = "sift"\n', "localize.scorer"),
        ("[map]\nkeyframe_spacing_m = -1\n", "map.keyframe_spacing_m"),
        ('[map]\nscorers = "edge-ncc"\n', "map.scorers"),
        ("[maps]\nx = 1\n", "maps"),
    ],
)
def test_a_wrong_key_type_or_range_is_an_error_naming_the_key(tmp_path, text, key):
    p = tmp_path / "c.toml"
    p.write_text(text)
    with pytest.raises(ConfigError) as err:
        for name, default in (("localize", LocalizeConfig()), ("map", MapBuildConfig())):
            load_section(p, name, default)
    assert err.value.field == key


def test_localize_with_a_bad_config_fails_and_writes_nothing(
    route_map, route_folders, tmp_path: Path, capsys
):
    _, query = route_folders
    p = tmp_path / "c.toml"
    p.write_text("[localize.filter]\nparticls = 100\n")
    out = tmp_path / "run"
    args = ["localize", "--map", str(route_map.path), str(query), "--config", str(p)]
    assert main([*args, "-o", str(out)]) == 2
    assert "localize.filter.particls" in capsys.readouterr().err
    assert not out.exists()


def test_build_map_reads_its_table_and_the_command_line_overrides_it(route_folders, tmp_path):
    ref, _ = route_folders
    p = tmp_path / "c.toml"
    p.write_text("[map]\nspacing_m = 2.0\nkeyframe_spacing_m = 4.0\nstop = 40\n")
    out = tmp_path / "map"
    assert main(["build-map", str(ref), "--config", str(p), "--stop", "20", "-o", str(out)]) == 0
    from vizloc.route.keyframes import load_map

    kmap = load_map(out)
    assert kmap.size == 10  # 20 frames 2 m apart, a key frame every 4 m


def test_the_particle_count_s_former_name_is_still_read_at_any_depth(tmp_path):
    from vizloc.route.run import config_from_meta, n_particles_of

    p = tmp_path / "old.toml"
    p.write_text("[localize.filter]\nparticles = 300\n")
    assert load_section(p, "localize", LocalizeConfig()).filter.n_particles == 300
    # a store written before the rename: its config and its metadata
    old = {"scorer": "combined", "filter": {"particles": 400}}
    assert config_from_meta(old).filter.n_particles == 400
    assert n_particles_of({"particles": 400}) == 400 == n_particles_of({"n_particles": 400})
