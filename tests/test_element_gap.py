"""benchmarks.element_gap on synthetic trajectories: the judge's per-element test, the per-element summary
(end / ever / first step / in order) and its one-line error. Its rollouts of a real checkpoint are tested with the
RPL run of tests/test_experiments.py."""

import numpy as np
import pytest

from benchmarks import element_gap as EG
from rpl_jax import kitchen_rules as KR


def test_element_done_is_the_judges_distance_test():
    start = np.asarray(KR.INIT_QPOS, np.float32)
    hinge = start.copy()
    hinge[list(KR.ELEMENT_INDICES["hinge cabinet"])] = KR.ELEMENT_GOALS["hinge cabinet"]
    near = hinge.copy()
    near[KR.ELEMENT_INDICES["hinge cabinet"][1]] -= 0.2  # 0.2 rad short of open: done at eps 0.3, not at 0.1
    done = EG.element_done(np.stack([start, hinge, near])[:, None], eps=0.1)  # [T=3, B=1, 7]
    k = KR.ELEMENTS.index("hinge cabinet")
    assert done.shape == (3, 1, 7) and not done[0].any()
    assert done[1, 0, k] and done[1, 0].sum() == 1 and not done[2, 0, k]
    assert EG.element_done(near[None, None], eps=0.3)[0, 0, k]


def test_summary_counts_end_ever_first_step_and_order():
    goal = ("microwave", "kettle")
    m, kt = KR.ELEMENTS.index("microwave"), KR.ELEMENTS.index("kettle")
    done = np.zeros((4, 3, 7), bool)  # [T, B, 7]
    done[1:, 0, m], done[2:, 0, kt] = True, True  # world 0: microwave at 1, kettle at 2, both kept: in order
    done[3:, 1, kt], done[1:3, 1, m] = True, True  # world 1: microwave at 1 then lost, kettle at 3
    done[2:, 2, kt] = True                          # world 2: kettle only
    s = EG.summarise(done, goal)
    assert s["success"] == pytest.approx(1 / 3) and s["in_order"] == pytest.approx(2 / 3)
    assert s["elements"]["microwave"] == {"end": pytest.approx(1 / 3), "ever": pytest.approx(2 / 3),
                                          "first_step": 1.0}
    assert s["elements"]["kettle"] == {"end": 1.0, "ever": 1.0, "first_step": pytest.approx(7 / 3)}
    none = EG.summarise(np.zeros((2, 2, 7), bool), goal)
    assert none["elements"]["kettle"]["first_step"] is None and none["success"] == 0 and none["in_order"] == 0


def test_unknown_physics_is_one_line_error():
    with pytest.raises(SystemExit, match=r"^unknown physics 'mjx'; choose from \['c', 'reference'\] or 'c@<timestep"):
        EG.main(["some/checkpoint", "--physics", "c", "mjx"])


def test_physics_names_and_timesteps():
    assert EG.parse_physics("c") == ("c", None) and EG.parse_physics("reference") == ("reference", None)
    assert EG.parse_physics("c@0.002") == ("c", 0.002)
    for bad in ("c@x", "c@0", "c@0.5", "reference@0.002", "mjx"):
        with pytest.raises(SystemExit, match=r"^unknown physics .*choose from \['c', 'reference'\] or 'c@<timestep"):
            EG.parse_physics(bad)
