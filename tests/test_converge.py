"""Every run gets there (docs/math.md sections 5 and 6): the paper's 4-robot trial from
starts that jammed under the reciprocal rule, and no collision from any start.

The jams are fixed start poses, rates and phases (``robots.poses``, ``rates_hz``,
``phases``): the starts of paper-4-robots seeds that did not converge within 60 s under
the reciprocal rows without clearance (observer mode: 0, 11, 16, 19, 39; consensus mode:
4, 17, 20, 24, 34, 35, 38 as well), written out so that they stay these starts whatever
the draws from a seed do.
"""

from __future__ import annotations

import copy

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from swarm.mission.scenario import load_scenario, parse_scenario
from swarm.sim.twin import run_twin

# start -> (axle poses [x, y, psi], rates Hz, phases), from the twin's draws at 6483ec7
JAMS = {
    0: ([[0.33640069, -0.538507204, 2.245637299], [-0.820271266, -0.945998561, -2.93056826],
         [0.613792402, 0.72632705, 1.442967727], [0.676738734, -0.905236088, -2.037915839]],
        [14.084507042, 11.764705882, 10.101010101, 10.989010989],
        [0.028169014085, 0.117647058824, 0.666666666667, 0.637362637363]),
    11: ([[-0.648083732, -0.033343112, 2.816930751], [0.130915098, -1.011934611, 0.765817199],
         [-0.772140001, 0.929750518, -0.82314048], [-0.958902875, -0.747602556, 0.071565618]],
        [12.658227848, 9.900990099, 8.928571429, 13.513513514],
        [0.658227848101, 0.50495049505, 0.8125, 0.540540540541]),
    16: ([[0.229984096, -0.111032679, -2.863221056], [-0.779507594, -0.398465509, 1.90016695],
         [0.282850951, -0.864965722, -1.98049041], [0.715760065, 0.613878918, 1.229141308]],
        [9.090909091, 12.820512821, 14.705882353, 14.925373134],
        [0.654545454545, 0.153846153846, 0.382352941176, 0.268656716418]),
    19: ([[-0.181906343, 0.754340815, 1.342170474], [-0.52510618, -0.94841146, 0.754722689],
         [0.470671746, 0.11828633, -0.421211739], [-0.274024848, 0.262191461, -0.365065083]],
        [12.5, 14.492753623, 8.333333333, 8.620689655],
        [0.75, 0.449275362319, 0.775, 0.534482758621]),
    39: ([[0.030686294, -0.017541259, 1.846915409], [-0.654633446, -0.319548447, -2.398207112],
         [0.941123922, 0.252654686, 2.2196069], [0.112553108, 1.050695287, -1.398685978]],
        [9.803921569, 10.869565217, 13.513513514, 13.698630137],
        [0.764705882353, 0.510869565217, 0.162162162162, 0.369863013699]),
    4: ([[0.985616915, 0.012714586, 3.042023016], [0.884158396, -0.765313257, -0.818536986],
         [0.312812543, -0.266423158, 2.946392115], [-0.048786896, 0.534762788, 2.695652296]],
        [9.259259259, 12.195121951, 12.987012987, 14.705882353],
        [0.657407407407, 0.121951219512, 0.493506493506, 0.485294117647]),
    17: ([[0.739611448, -0.764964831, 2.088192286], [0.21283108, -0.240937324, -2.9105137],
         [-0.661246104, -0.269526158, 0.424365162], [-0.909841551, 0.932104968, 0.687004343]],
        [8.064516129, 9.259259259, 9.174311927, 11.235955056],
        [0.564516129032, 0.444444444444, 0.917431192661, 0.808988764045]),
    20: ([[-0.503504836, -0.15482867, 0.880756864], [-0.194501182, -0.7575484, -1.442061045],
         [-0.834086, 1.067311944, -1.24486258], [0.477704501, -0.058154646, -2.680770852]],
        [8.333333333, 13.698630137, 13.698630137, 8.064516129],
        [0.325, 0.082191780822, 0.465753424658, 0.612903225806]),
    24: ([[-0.245817523, -0.224726001, 2.783160649], [0.846348295, -0.807815486, -2.947133495],
         [0.517603695, 0.546215898, 1.903427961], [0.344181713, -0.239963771, 0.641190423]],
        [8.26446281, 10.309278351, 10.638297872, 9.259259259],
        [0.636363636364, 0.432989690722, 0.712765957447, 0.37037037037]),
    34: ([[-0.907058863, 0.691489888, 2.584595769], [-0.558359107, 0.212246492, 1.116935424],
         [0.768298529, 0.699679115, 1.639384073], [0.085296407, 1.018465539, -2.018732446]],
        [14.084507042, 14.925373134, 14.285714286, 8.849557522],
        [0.380281690141, 0.910447761194, 0.085714285714, 0.309734513274]),
    35: ([[-0.286963631, -0.175857284, 1.951283137], [0.952498267, 0.837115594, 2.540725469],
         [-0.767903119, -1.090496658, 1.966288628], [-0.041311005, 0.901999592, -2.118972165]],
        [14.925373134, 10.526315789, 8.0, 8.333333333],
        [0.014925373134, 0.578947368421, 0.568, 0.1]),
    38: ([[-0.037535925, -0.600117199, 1.480091857], [0.392689862, 0.181540855, 1.069315328],
         [0.784637003, -0.861631004, -0.635011617], [-0.828785041, -0.86828176, 0.155059373]],
        [10.752688172, 10.869565217, 9.523809524, 13.888888889],
        [0.516129032258, 0.619565217391, 0.628571428571, 0.180555555556]),
}

BASE = load_scenario("paper-4-robots")


def _scenario(start: int, mode: str, duration_s: float, **control) -> object:
    poses, rates, phases = JAMS[start]
    raw = copy.deepcopy(BASE.raw)
    raw["robots"].update(poses=poses, rates_hz=rates, phases=phases)
    raw.setdefault("control", {}).update(control)
    raw["duration_s"] = duration_s
    return parse_scenario(raw, f"paper-4-robots (jam {start})").with_overrides(estimator=mode)


@pytest.mark.slow
@pytest.mark.parametrize("mode", ["observer", "consensus"])
@pytest.mark.parametrize("start", sorted(JAMS))
def test_a_start_that_jammed_the_reciprocal_rule_converges(start, mode):
    s = run_twin(_scenario(start, mode, 25.0)).summary
    assert s["converged"], (start, mode, s["final_error"])
    assert s["time_to_converge_s"] <= 20.0
    assert s["collisions_true"] == 0 and s["min_separation_true_m"] >= 0.5


@pytest.mark.slow
@pytest.mark.parametrize("start", [11, 16, 4])
def test_the_reciprocal_rule_without_clearance_still_jams_there(start):
    # the paper's constraint (10) taken by both robots (the reciprocal rule) stays an
    # option, and these starts show what the barrier and the clearance changed
    s = run_twin(_scenario(start, "observer", 30.0, safety="reciprocal",
                           clearance_gain=0.0)).summary
    assert not s["converged"] and s["collisions_true"] == 0


@pytest.mark.slow
@settings(max_examples=12, deadline=None, derandomize=True,
          suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 10**6), lo=st.floats(6.0, 15.0), spread=st.floats(0.0, 10.0),
       mode=st.sampled_from(["observer", "consensus"]),
       safety=st.sampled_from(["barrier", "barrier", "reciprocal"]))
def test_no_pair_ever_comes_closer_than_two_rho(seed, lo, spread, mode, safety):
    raw = copy.deepcopy(BASE.raw)
    raw["robots"]["rate_hz"] = [lo, lo + spread]
    raw.setdefault("control", {})["safety"] = safety
    raw["duration_s"] = 20.0
    sc = parse_scenario(raw, "paper-4-robots").with_overrides(seed=seed, estimator=mode)
    s = run_twin(sc, stop_when_converged=False).summary
    assert s["collisions_true"] == 0
    assert s["min_separation_true_m"] >= 2 * sc.robot.rho, (seed, lo, spread, mode)
