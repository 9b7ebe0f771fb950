"""Each script holds its algorithm in full, so the algorithm code that two scripts share stands in
each of them on purpose: the env factory in all three, and the returns, advantages, loss, update
and pipeline order of the two PPO scripts. These copies must stay word for word the
same: a fix made to one copy fails here until it is made to the others. Everything else that the
scripts share is plumbing, written once in cleanrl_style/plumbing/. (The maths that the PPO
scripts share is also checked for equal outputs in test_ppo_continuous.py.)"""

import inspect

import pytest

IN_ALL_THREE = ["make_env"]
IN_BOTH_PPO = ["mlp", "normalize_obs", "cut_value_weights", "discounted_returns", "gae_advantages", "normalize",
               "returns_and_advantages", "clipped_policy_loss", "ppo_loss", "update_agent"]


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
