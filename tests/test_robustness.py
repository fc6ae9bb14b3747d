import numpy as np

from nhcodegen import robustness
from nhcodegen.bind import CController
from nhcodegen.controllers import PythonMPC
from nhcodegen.ocp import OCP, OCPSpec


def test_random_starts_keep_bounds(nh_build, pendulum):
    with CController(nh_build) as c:
        c.set_option("max_iter", 200)  # infeasible starts: bounded work per solve
        r = robustness.run(pendulum, {"nh [c]": c, "short [python]": PythonMPC(OCP(pendulum, OCPSpec("short", 8)))},
                           starts=3, seed=1, steps=40)
    assert set(r["table"]) == {"nh [c]", "short [python]"}
    for name, t in r["table"].items():
        assert t["runs"] == 3 and 0 <= t["feasible_rate"] <= 1
        assert t["inputs_always_in_bounds"], name
        assert t["states_in_bounds_after_success"], name
        assert t["feasible_rate"] == np.mean([run["feasible"] for run in r["runs"][name]])
    x0 = np.array([run["x0"] for run in r["runs"]["nh [c]"]])
    lo = pendulum.sample_center - pendulum.sample_halfwidth
    assert (x0 >= lo).all() and (x0 <= pendulum.sample_center + pendulum.sample_halfwidth).all()
    np.testing.assert_array_equal(x0, robustness.initial_states(pendulum, 3, 1))  # seeded
    assert "bounds held" in robustness.format_table(r)
