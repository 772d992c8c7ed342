"""examples/custom_goal.py and the README's RRF snippet both run, on the toy env of test_rollout.

The README block between `<!-- example:start -->` and `<!-- example:end -->` is executed as written, with
`rpl_jax.KitchenEnv` swapped for a factory of `ToyKitchen` (the MJX kitchen compiles for minutes on CPU), so
the snippet a reader copies is the code this test ran. It must leave a `metrics` dict of finite values.
"""

import re
import sys
from pathlib import Path

import jax
import numpy as np
import pytest
from test_rollout import ToyKitchen

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
START, END = "<!-- example:start -->", "<!-- example:end -->"


def _assert_finite_metrics(metrics, iterations):
    assert isinstance(metrics, dict) and metrics
    for k, v in metrics.items():
        assert np.all(np.isfinite(np.asarray(v))), k
    for k in ("rrf/low_return", "rrf/success", "npg/kl", "value/loss_after"):
        assert np.shape(metrics[k]) == (iterations,), (k, np.shape(metrics[k]))
    np.testing.assert_array_equal(metrics["rrf/iteration"], np.arange(iterations))
    assert 0.0 <= float(metrics["eval/mean_success"]) <= 1.0
    assert np.all(np.asarray(metrics["npg/kl"]) > 0)  # the policy did move


def readme_snippet(path: Path | None = None) -> str:
    """The ```python block between the example markers of `path` (README.md); fails, not skips, if missing."""
    path = README if path is None else path
    text = path.read_text()
    if START not in text or END not in text:
        pytest.fail(f"{path.name} has no {START} ... {END} block: paste the RRF example snippet (a ```python "
                    f"block, see examples/custom_goal.py) between these two markers")
    block = text.split(START, 1)[1].split(END, 1)[0]
    match = re.search(r"```python\n(.*?)```", block, re.DOTALL)
    if match is None:
        pytest.fail(f"the {START} ... {END} block of {path.name} holds no ```python code block")
    return match.group(1)


def test_custom_goal_example_runs_on_toy_env():
    sys.path.insert(0, str(ROOT))
    try:
        from examples.custom_goal import main
    finally:
        sys.path.remove(str(ROOT))
    metrics = main(env=ToyKitchen(), iterations=2)
    _assert_finite_metrics(metrics, 2)


def test_readme_snippet_runs_on_toy_env(monkeypatch):
    code = readme_snippet()
    import rpl_jax
    import rpl_jax.env_mjx

    made = []

    def toy_kitchen(*args, **kwargs):  # stands in for KitchenEnv(config) whatever the snippet passes
        made.append(ToyKitchen())
        return made[-1]

    monkeypatch.setattr(rpl_jax, "KitchenEnv", toy_kitchen)
    monkeypatch.setattr(rpl_jax.env_mjx, "KitchenEnv", toy_kitchen)
    namespace = {"__name__": "readme_example"}
    exec(compile(code, str(README), "exec"), namespace)  # noqa: S102 (running the snippet is the test)
    assert made, "the README snippet never built its env with rpl_jax.KitchenEnv"
    assert "metrics" in namespace, "the README snippet must leave its results in `metrics`"
    metrics = namespace["metrics"]
    iterations = int(np.shape(metrics["rrf/low_return"])[0])
    assert iterations >= 1
    _assert_finite_metrics(jax.device_get(metrics), iterations)
