"""The algorithms, one module each, behind the interface in ``base.py``:

- ``td3.py``: TD3 (Fujimoto et al. 2018); DDPG is TD3 with one critic, no delay and no target smoothing.
- ``sac.py``: SAC (Haarnoja et al. 2018) with the learned temperature of the follow-up paper.

The loop, evaluation, logs, checkpoints, rl-eval and the sweeps only talk to ``Agent``; the README's "Adding an
algorithm" section lists the four places a new one touches.
"""
