"""The TorchRL MAPPO example trains end to end and its greedy evaluation reports sane numbers."""

from __future__ import annotations

import importlib.util
import json
import math
import sys
from pathlib import Path

import pytest

pytest.importorskip("torchrl")

EXAMPLE = Path(__file__).resolve().parents[1] / "examples" / "torchrl_ppo.py"


def _load():
    spec = importlib.util.spec_from_file_location("torchrl_ppo", EXAMPLE)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses look their module up there
    spec.loader.exec_module(module)
    return module


# TorchRL's own warnings are not this test's business, except the one about normalising the
# advantage across the agent dimension, which the example must not earn (the last filter wins).
@pytest.mark.filterwarnings("ignore::UserWarning", "ignore::FutureWarning",
                            "error:You requested advantage normalization:UserWarning")  # fmt: skip
def test_example_trains_and_evaluates(tmp_path: Path) -> None:
    ex = _load()
    out = tmp_path / "result.json"
    # Two PPO batches on the small mission: the policy must change (the loss reaches the
    # weights) and the held-out evaluation must fly every episode to an end.
    ex.main(["--mission", "small", "--frames", "2000", "--frames-per-batch", "1000", "--eval-episodes", "10",
             "--out", str(out)])  # fmt: skip
    res = json.loads(out.read_text())
    assert len(res["reward_per_slot"]) == 2
    assert res["policy_change"] > 0  # the PPO loss reaches the shared actor's weights
    assert all(r > 0 for r in res["reward_per_slot"])  # coverage/communication gains were collected
    assert 0.0 <= res["success_rate"] <= 1.0
    assert 0.0 < res["coverage"] <= 1.0 and 0.0 <= res["communication"] <= 1.0
    if res["success_rate"] > 0:
        assert 0 < res["completion_slot"] <= 200
    else:
        assert math.isnan(res["completion_slot"])
    assert res["config"]["reward_weights"] == [0.5, 0.5]
