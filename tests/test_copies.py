"""Each script holds its algorithm in full, so the algorithm code that two scripts share stands in
each of them on purpose: the env factory in all three, and the returns, advantages, loss, update
and reward scaling of the two PPO scripts. These copies must stay word for word the
same: a fix made to one copy fails here until it is made to the others. Definitions that are
alike but not the same (by difflib's ratio of their lines) are the algorithm's own variants, each
listed with its reason; any other near-copy fails. Everything else that the scripts share is
plumbing, written once in cleanrl_style/plumbing/. (The maths that the PPO scripts share is also
checked for equal outputs in test_ppo_continuous.py.)"""

import difflib
import inspect
import itertools

import pytest

IN_ALL_THREE = ["make_env"]
IN_BOTH_PPO = ["mlp", "normalize_obs", "cut_value_weights", "discounted_returns", "gae_advantages", "normalize",
               "returns_and_advantages", "clipped_policy_loss", "ppo_loss", "update_agent", "RewardScaler"]
# alike between the PPO scripts, not the same, and why each differs
NEAR_COPIES = {
    "Rollout": "the actions' storage: one int64 index per env for the discrete policy, a float32 vector for the Gaussian",
    "Collector": "acting: a categorical sample, or a Gaussian one at the step's std, clipped to the action space",
    "main": "the loop of each script: the std schedule and its log, the Gaussian's action size, its own presets",
}
# alike enough to read as a copy: the share of matching lines, and the length that makes it matter
NEAR, SHORTEST = 0.8, 6


@pytest.mark.parametrize("name", IN_ALL_THREE)
def test_copies_in_all_three_scripts_are_the_same(ddqn, ppo, ppo_continuous, name):
    assert inspect.getsource(getattr(ddqn, name)) == inspect.getsource(getattr(ppo, name))
    assert inspect.getsource(getattr(ppo, name)) == inspect.getsource(getattr(ppo_continuous, name))


@pytest.mark.parametrize("name", IN_BOTH_PPO)
def test_copies_in_the_two_ppo_scripts_are_the_same(ppo, ppo_continuous, name):
    assert inspect.getsource(getattr(ppo, name)) == inspect.getsource(getattr(ppo_continuous, name))


def test_no_plumbing_stands_in_a_script(ddqn, ppo, ppo_continuous):
    """The definitions that two scripts share are the copies above: none of another kind is written twice."""
    scripts = {"ddqn": ddqn, "ppo": ppo, "ppo_continuous": ppo_continuous}
    sources = {name: {key: inspect.getsource(value) for key, value in vars(module).items()
                      if (inspect.isfunction(value) or inspect.isclass(value)) and value.__module__ == module.__name__}
               for name, module in scripts.items()}
    shared = {key for a in sources for b in sources if a < b for key in sources[a]
              if key in sources[b] and sources[a][key] == sources[b][key] and sources[a][key].count("\n") >= 6}
    assert shared <= set(IN_ALL_THREE) | set(IN_BOTH_PPO), shared


def definitions(module) -> dict[str, list[str]]:
    """Each function and class a script defines, as its non-blank lines without their indentation."""
    return {name: [line.strip() for line in inspect.getsource(value).splitlines() if line.strip()]
            for name, value in vars(module).items()
            if (inspect.isfunction(value) or inspect.isclass(value)) and value.__module__ == module.__name__}


def near_copies(sources: dict[str, dict[str, list[str]]]) -> dict[tuple[str, str], float]:
    """{(script:name, script:name): ratio} for definitions of two scripts (`definitions` of each) alike by
    NEAR or more, not the same."""
    found = {}
    for a, b in itertools.combinations(sources, 2):
        for key_a, lines_a in sources[a].items():
            for key_b, lines_b in sources[b].items():
                if lines_a == lines_b or min(len(lines_a), len(lines_b)) < SHORTEST:
                    continue
                ratio = difflib.SequenceMatcher(None, lines_a, lines_b, autojunk=False).ratio()
                if ratio >= NEAR:
                    found[(f"{a}:{key_a}", f"{b}:{key_b}")] = ratio
    return found


@pytest.mark.slow
def test_near_copies_are_the_listed_variants_of_the_algorithm(ddqn, ppo, ppo_continuous):
    found = near_copies({name: definitions(module) for name, module in
                         {"ddqn": ddqn, "ppo": ppo, "ppo_continuous": ppo_continuous}.items()})
    listed = {(f"ppo:{name}", f"ppo_continuous:{name}") for name in NEAR_COPIES}
    assert set(found) <= listed, {pair: round(ratio, 2) for pair, ratio in found.items() if pair not in listed}
    # an entry that is no longer alike (made the same, or rewritten apart) leaves the list
    assert listed <= set(found), listed - set(found)


def test_a_near_copy_is_caught_by_its_share_of_matching_lines():
    one = ["def f(x):", "a = x + 1", "b = a * 2", "c = b - 3", "d = c / 4", "e = d ** 5", "return e"]
    other = [line.replace("c = b - 3", "c = b - 4") for line in one]  # 6 lines of 7 alike: 2 * 6 / 14
    renamed = ["def g(y):", "p = y % 7", "q = p // 2", "r = q & 3", "s = r | 4", "t = s ^ 5", "return t"]
    found = near_copies({"a": {"f": one}, "b": {"f": other, "g": renamed, "same": one}})
    assert found == {("a:f", "b:f"): pytest.approx(12 / 14)}  # the copy word for word is the lists' to decide
    assert near_copies({"a": {"f": one[:5]}, "b": {"f": other[:5]}}) == {}  # too short to matter
