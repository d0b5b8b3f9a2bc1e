"""Typed YAML configs with overrides."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import pytest

from hoi.anchors import AnchorConfig
from hoi.config import ConfigError, config_to_dict, load_config, save_config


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


@pytest.mark.parametrize(
    ("overrides", "message"),
    [
        (["inner.method=c"], r"inner\.method: 'c' is not one of \['a', 'b'\]"),
        (["inner.cout=3"], r"unknown key\(s\) \['cout'\]"),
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
    with pytest.raises(ConfigError, match=r"bad.yaml: unknown key\(s\) \['nme'\]"):
        load_config(Outer, f)
