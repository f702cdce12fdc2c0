"""MetaWorld (v3) environments and labelled behaviour policies for chapter 5's offline data.

Chapter 5 evaluates policy-labeled preference learning (PPL) on six MetaWorld tasks
(App. C.4.2: Bin-Picking, Button-Press, Door-Open, Drawer-Open, Plate-Slide, Sweep-Into).
The offline datasets follow CPL's generation protocol (§5.3.1, App. C.4.4): goal-observable
states, a fresh random goal/object placement at every reset, 250-step episodes that are *not*
cut at success, and behaviour policies of about 20% and 50% success whose per-step action
density is known (PPL's "policy label").  This module gathers, under one import path, the
environment layer (:mod:`~distalign.envs.metaworld_env`) and the scripted experts, their
calibration and the advantage oracle (:mod:`~distalign.envs.metaworld_experts`):

* :func:`make_env` - one goal-observable, seeded, 250-step environment (gymnasium API);
* :func:`get_state` / :func:`set_state` - a faithful snapshot of everything the next steps
  depend on (MetaWorld's own ``get_env_state`` keeps only ``qpos``/``qvel``);
* :class:`ExpertPolicy`, :class:`NoisyExpert` - the scripted ``metaworld.policies`` expert
  and its Gaussian perturbation ``a ~ N(mu(s), sigma^2 I)`` whose label ``(mu(s), log sigma)``
  is the exact density of the recorded action;
* :func:`rollout`, :func:`success_rate`, :func:`calibrate`, :func:`calibration_table` -
  episodes with labels, and the sigma that gives a target success rate.

The dissertation's suboptimal policies are noisy SAC checkpoints (App. C.4.4); we have no
checkpoints, so the noisy scripted expert stands in for them: what PPL needs from a behaviour
policy is a known density and a controllable success rate, and both hold exactly here.

MetaWorld is optional: it is imported lazily, so ``import distalign.envs.metaworld`` works
without it and every entry point raises one :class:`UserError` telling how to install it.
"""

from __future__ import annotations

from distalign.envs.metaworld_env import (  # noqa: F401 (re-exported)
    ACTION_DIM,
    EPISODE_LENGTH,
    MISSING_MESSAGE,
    TASKS,
    GoalObservableMetaWorld,
    get_state,
    load_metaworld,
    make_env,
    policy_class,
    resolve_task,
    set_state,
)
from distalign.envs.metaworld_experts import (  # noqa: F401 (re-exported)
    BEHAVIOURS,
    ORACLE_SCORERS,
    PARAM_BOUNDS,
    BiasedExpert,
    CalibrationPoint,
    CalibrationRow,
    ExpertPolicy,
    NoisyExpert,
    advantage_sum,
    calibrate,
    calibration_table,
    check_advantage_oracle,
    expert_value,
    format_calibration_table,
    gaussian_log_prob,
    make_behaviour,
    record_episode,
    rollout,
    success_rate,
    window_starts,
)
