"""Single-file Double DQN and PPO scripts (ddqn.py, ppo.py, ppo_continuous.py), each an algorithm
read top to bottom, and `plumbing`, the package of what every one of them needs besides its
algorithm. Run a script as a file or as a module:

    python cleanrl_style/ppo.py lunarlander-fast
    python -m cleanrl_style.ppo lunarlander-fast
"""
