"""Environments with exact ground truth (chapter 3's stochastic N-Chain).

Importing this package registers ``distalign/NChain-v0`` with gymnasium, so
``gymnasium.make("distalign/NChain-v0", right_modes=(8, 10))`` works after
``import distalign.envs``.
"""

from distalign.envs.nchain import register_envs

register_envs()
