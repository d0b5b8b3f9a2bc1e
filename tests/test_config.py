"""Typed YAML configs with overrides."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Literal

import pytest

from hoi.anchors import AnchorConfig
from hoi.config import (
    Check,
    ConfigError,
    Fraction,
    ImageSide,
    Interval,
    NonNegativeInt,
    PositiveInt,
    Range,
    Seed,
    check_config,
    config_to_dict,
    field_help,
    flag_overrides,
    load_config,
    save_config,
    split_overrides,
)


@dataclass(frozen=True)
class Inner:
    count: int = 4
    method: Literal["a", "b"] = "a"


@dataclass(frozen=True)
class Outer:
    name: str = "x"
    scale: float = 1.0
    resolution: tuple[int, int] = (256, 256)
    root: Path | None = None
    inner: Inner = field(default_factory=Inner)
    anchors: AnchorConfig = field(default_factory=AnchorConfig)


def test_defaults_file_and_overrides(tmp_path):
    f = tmp_path / "c.yaml"
    f.write_text("name: y\ninner:\n  count: 8\nanchors:\n  object_count: 32\n")
    cfg = load_config(Outer, f, ["inner.method=b", "resolution=[64,48]", "scale=2", "root=/data/behave"])
    assert cfg == Outer(
        name="y",
        scale=2.0,
        resolution=(64, 48),
        root=Path("/data/behave"),
        inner=Inner(8, "b"),
        anchors=AnchorConfig(object_count=32),
    )
    assert isinstance(cfg.scale, float)
    save_config(cfg, tmp_path / "saved.yaml")
    assert load_config(Outer, tmp_path / "saved.yaml") == cfg
    assert config_to_dict(cfg)["resolution"] == [64, 48]


def test_exponent_floats_without_a_dot(tmp_path):
    # YAML 1.1 (PyYAML) reads 3e-4 as a string; a float field takes it as the number (trainer.lr=3e-4).
    assert load_config(Outer, None, ["scale=3e-4"]).scale == 3e-4
    f = tmp_path / "c.yaml"
    f.write_text("scale: -1E5\n")
    assert load_config(Outer, f).scale == -1e5
    with pytest.raises(ConfigError, match="expected a number"):
        load_config(Outer, None, ["scale=3e"])
    assert load_config(Outer, None, ["name=1e-4"]).name == "1e-4"  # a string field keeps the text


@pytest.mark.parametrize(
    ("overrides", "message"),
    [
        (["inner.method=c"], r"inner\.method: 'c' is not one of \['a', 'b'\]"),
        (["inner.cout=3"], r"^inner\.cout: unknown key; Inner has \['count', 'method'\]"),
        (["inner.count=3.5"], "expected an integer"),
        (["resolution=[1,2,3]"], "expected 2 values"),
        (["scale"], "expected key=value"),
    ],
)
def test_bad_values_name_the_key(overrides, message):
    with pytest.raises(ConfigError, match=message):
        load_config(Outer, None, overrides)


def test_bad_file(tmp_path):
    with pytest.raises(ConfigError, match="does not exist"):
        load_config(Outer, tmp_path / "none.yaml")
    f = tmp_path / "bad.yaml"
    f.write_text("inner: [1, 2\n")
    with pytest.raises(ConfigError, match="bad.yaml: not valid YAML"):
        load_config(Outer, f)
    f.write_text("nme: y\n")
    with pytest.raises(ConfigError, match=r"bad.yaml: nme: unknown key; Outer has"):
        load_config(Outer, f)


# --- ranges, --set splitting, file encoding, flags derived from fields -------------------------------------


@dataclass(frozen=True)
class Ranged:
    count: PositiveInt = 4
    seed: Seed = 0
    ratio: Fraction = 0.5
    size: tuple[ImageSide, ImageSide] = (64, 48)
    band: Annotated[tuple[float, float], Interval(0, 1, open_lo=True)] = (0.2, 0.8)
    pair: Annotated[tuple[NonNegativeInt, PositiveInt], Check(lambda s: s[0] < s[1], "I < N")] = (0, 1)
    redraws: Annotated[int, Range(0, 10)] = 5  # redraws per view
    inner: Inner = field(default_factory=Inner)


@pytest.mark.parametrize(
    ("override", "message"),
    [
        ("count=0", r"^count: 0 is out of range; allowed >= 1$"),
        ("seed=-1", r"^seed: -1 is out of range; allowed \[0, 4294967295\]$"),
        (f"seed={2**32}", r"^seed: 4294967296 is out of range"),
        ("ratio=1.5", r"^ratio: 1.5 is out of range; allowed \[0, 1\]$"),
        ("ratio=.nan", r"^ratio: nan is out of range"),
        ("size=[15,48]", r"^size\[0\]: 15 is out of range; allowed \[16, 8192\]$"),
        ("size=[64,9000]", r"^size\[1\]: 9000 is out of range"),
        ("band=[0,0.5]", r"^band: \[0.0, 0.5\] is not an interval lo <= hi with both ends in \(0, 1\]$"),
        ("band=[0.6,0.5]", r"^band: \[0.6, 0.5\] is not an interval"),
        ("pair=[2,2]", r"^pair: \(2, 2\) is not allowed; it needs I < N$"),
        ("redraws=11", r"^redraws: 11 is out of range; allowed \[0, 10\]$"),
    ],
)
def test_ranges_name_key_value_and_range(override, message):
    with pytest.raises(ConfigError, match=message) as err:
        load_config(Ranged, None, [override])
    assert err.value.key.split("[")[0] == override.split("=")[0]


def test_ranges_apply_to_yaml_files_and_name_the_file(tmp_path):
    f = tmp_path / "r.yaml"
    f.write_text("count: 3\nratio: 2.0\n")
    with pytest.raises(ConfigError, match=r"r\.yaml: ratio: 2.0 is out of range"):
        load_config(Ranged, f)
    # The same bad value set by an override names the key only: the file did not set it.
    f.write_text("count: 3\n")
    with pytest.raises(ConfigError, match=r"^ratio: 2.0 is out of range"):
        load_config(Ranged, f, ["ratio=2"])
    assert load_config(Ranged, f, ["ratio=1"]).ratio == 1.0


def test_check_config_catches_direct_construction():
    assert check_config(Ranged()) == Ranged()
    with pytest.raises(ConfigError, match=r"count: 0 is out of range"):
        check_config(Ranged(count=0))


def test_real_configs_pass_their_own_ranges():
    from hoi.latent_build import LatentBuildConfig

    assert check_config(LatentBuildConfig()) == LatentBuildConfig()
    assert check_config(AnchorConfig()) == AnchorConfig()


@pytest.mark.parametrize(
    ("text", "parts"),
    [
        ("cameras.fill=[0.5,0.7],min_visible_ratio=0.4", ["cameras.fill=[0.5,0.7]", "min_visible_ratio=0.4"]),
        ("a={x: 1, y: 2},b='p,q',c=\"r,s\"", ["a={x: 1, y: 2}", "b='p,q'", 'c="r,s"']),
        ("a=[[1,2],[3,4]],b=1", ["a=[[1,2],[3,4]]", "b=1"]),
        (["a=1,b=[1,2]", "c=3"], ["a=1", "b=[1,2]", "c=3"]),
        (",a=1,,", ["a=1"]),
        ("split=a,b,views=3", ["split=a,b", "views=3"]),
        ("views,a=1", ["views", "a=1"]),
    ],
)
def test_split_overrides_keeps_commas_inside_brackets_and_quotes(text, parts):
    assert split_overrides(text) == parts


def test_readme_set_example_and_repeated_sets():
    cfg = load_config(Ranged, None, split_overrides(["band=[0.5,0.7],ratio=0.4", "inner.count=9"]))
    assert (cfg.band, cfg.ratio, cfg.inner.count) == ((0.5, 0.7), 0.4, 9)


@pytest.mark.parametrize(
    ("override", "message"),
    [
        ("band=[0.5,", r"^band: '\[0.5,' is not a YAML value"),
        ("=3", r"the key before '=' must be a dotted name"),
        ("inner..count=3", r"the key before '=' must be a dotted name"),
        ("count.x=3", r"^count: expected an integer, got \{'x': 3\}"),
    ],
)
def test_override_parse_errors_name_the_key(override, message):
    with pytest.raises(ConfigError, match=message):
        load_config(Ranged, None, [override])


def test_non_utf8_and_oversized_yaml_name_the_file(tmp_path):
    f = tmp_path / "latin.yaml"
    f.write_bytes("name: caf\xe9\n".encode("latin-1"))
    with pytest.raises(ConfigError, match=r"latin\.yaml: not UTF-8 text \(byte 9"):
        load_config(Outer, f)
    f.write_text("x: " + "y" * (2 << 20))
    with pytest.raises(ConfigError, match=r"latin\.yaml: .* too large for a config file"):
        load_config(Outer, f)
    f.write_text("[" * 5000 + "]" * 5000)
    with pytest.raises(ConfigError, match=r"latin\.yaml: (nested too deeply|the top level)"):
        load_config(Outer, f)


def test_empty_path_refused():
    with pytest.raises(ConfigError, match=r"^root: an empty path is not allowed"):
        load_config(Outer, None, ["root=''"])


def test_field_help_and_flag_overrides_follow_the_dataclass():
    helps = field_help(Ranged)
    assert set(helps) == {"count", "seed", "ratio", "size", "band", "pair", "redraws"}  # no nested section
    assert helps["redraws"] == "int in [0, 10]; default 5. redraws per view"
    assert helps["size"].startswith("a,b of int in [16, 8192]; default 64,48")
    assert flag_overrides(Outer, {"name": "a: b", "resolution": "64x48", "root": None}) == [
        "name='a: b'",
        "resolution=[64,48]",
    ]
    cfg = load_config(Outer, None, flag_overrides(Outer, {"name": "it's", "resolution": "64,48"}))
    assert (cfg.name, cfg.resolution) == ("it's", (64, 48))
