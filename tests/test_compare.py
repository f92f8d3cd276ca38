"""The paper's comparison: method variants, one run folder each, reference lines and table."""

from __future__ import annotations

import json

import pytest
from conftest import MISSIONS

from policies.experiments.compare import compare, parse_variant


def test_variant_specs() -> None:
    assert parse_variant("static") == ("static", {})
    assert parse_variant("static[static_weight_cov=0.1]") == ("static", {"static_weight_cov": 0.1})
    assert parse_variant("hdwdrl[delta_0=0.15,delta_min=0.15]") == ("hdwdrl", {"delta_0": 0.15, "delta_min": 0.15})


def test_variants_and_sweep_grids_accept_the_same_settings() -> None:
    """One table of settings (policies.learner.config.setting_types) for `compare` variants and sweep
    grids: every scalar Config field but the run's own method, seed and lengths."""
    from policies.learner.config import RUN_FIELDS, setting_types

    types = setting_types()
    assert not RUN_FIELDS & set(types) and {"delta_0", "teacher", "share_parameters"} <= set(types)
    assert parse_variant("hdwdrl[share_parameters=false,teacher=none,n_step=3]") == (
        "hdwdrl", {"share_parameters": False, "teacher": "none", "n_step": 3})  # fmt: skip
    for bad in ("hdwdrl[seed=3]", "hdwdrl[episodes=10]"):
        with pytest.raises(ValueError, match="is not key=value"):
            parse_variant(bad)
    with pytest.raises(ValueError, match="share_parameters must be a bool"):
        parse_variant("hdwdrl[share_parameters=yes]")


@pytest.mark.parametrize(
    ("spec", "expect"),
    [
        ("ppo", "unknown method 'ppo'"),
        ("static[w=0.1]", "is not key=value"),
        ("static[static_weight_cov=high]", "static_weight_cov must be a float"),
        ("static[static_weight_cov=0.1", "expected METHOD"),
    ],
)
def test_bad_variant_specs(spec: str, expect: str) -> None:
    with pytest.raises(ValueError, match=expect):
        parse_variant(spec)


def test_small_comparison_with_a_variant(tmp_path) -> None:
    """Two methods, one of them a static variant, one seed, a few episodes: every run has its folder,
    the table names both and every reference planner, the figure is written."""
    out = tmp_path / "cmp"
    # The process pool: a local Ray's start-up took minutes on a busy machine (tests/test_sweep.py
    # checks that Ray gives the same figures).
    s = compare(str(MISSIONS / "small.toml"), out, seeds=1, episodes=6, eval_every=3, jobs=1, progress=False,
                methods=("static", "static[static_weight_cov=0.9]"), backend="pool")  # fmt: skip
    assert [row["method"] for row in s["methods"]] == ["static", "static[static_weight_cov=0.9]"]
    assert set(s["reference"]) == {"lawnmower", "greedy", "coverage", "comm", "random"}
    assert (out / "static" / "seed0" / "policy.pt").exists()
    assert (out / "static_static_weight_cov=0.9" / "seed0" / "policy.pt").exists()
    cfg = json.loads((out / "static_static_weight_cov=0.9" / "seed0" / "config.json").read_text())
    assert cfg["static_weight_cov"] == 0.9
    table = (out / "compare.md").read_text()
    assert "static[static_weight_cov=0.9]" in table and "coverage (reference)" in table
    assert (out / "curves.png").stat().st_size > 10_000
