"""How many instances each source yields: a dataset source re-renders every instance unless capped."""

from __future__ import annotations

import pytest

from hoi.config import load_config

TINY = ["views=1", "resolution=[32,24]", "contact_sheet=false", "workers=1"]


@pytest.fixture(scope="module")
def nine(tmp_path_factory):
    """A suite dataset of 9 synthetic instances: one more than the synthetic source's default count."""
    from render.config import RenderConfig
    from render.pipeline import render_dataset

    out = tmp_path_factory.mktemp("nine")
    render_dataset(load_config(RenderConfig, None, [f"out={out}", "instances=9", *TINY]), progress=False)
    return out


def _keys(overrides):
    from hoi.body import build_body_model
    from render.config import RenderConfig
    from render.instance_render import build_render_source

    cfg = load_config(RenderConfig, None, overrides)
    return build_render_source(cfg, build_body_model("anny")).keys()


def test_dataset_source_takes_every_instance_by_default(nine):
    from hoi.datasets.suite import SuiteDataset

    ids = SuiteDataset(nine).instance_ids()
    assert len(ids) == 9
    assert _keys(["source=dataset", f"root={nine}"]) == ids
    assert _keys(["source=dataset", f"root={nine}", "instances=4"]) == ids[:4]


def test_synthetic_source_defaults_to_eight():
    assert _keys([]) == [f"{i:06d}" for i in range(8)]
    assert _keys(["instances=3", "first_instance=10"]) == ["000010", "000011", "000012"]
