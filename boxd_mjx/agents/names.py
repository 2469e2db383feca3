"""The names the learner registry, BOXD and the annealing schedule know.

Plain tuples that import nothing, so the command line can list and check them without loading
JAX. `boxd_mjx.agents.registry`, `boxd_mjx.agents.boxd` and `boxd_mjx.agents.schedule` take their names from here.
"""

# Baselines (plain-MLP critics) and BOXD over each base (DroQ critics).
LEARNERS: tuple[str, ...] = ("td3", "sac", "redq", "boxd-td3", "boxd-sac", "boxd-redq")

# The paper's comparison algorithms (its Appendix C and E).
COMPARISONS: tuple[str, ...] = ("oac", "derl-td3", "derl-sac", "top", "bro", "bro-boxd")

ALL_LEARNERS: tuple[str, ...] = LEARNERS + COMPARISONS

# How BOXD's explore actor reduces its n critics: as its base does, their mean, or their max.
EXPLORE_ACTOR_REDUCTIONS: tuple[str, ...] = ("base", "mean", "max")

# The explore critics' target over their n critics: the max (Eq. 7, the UCB) or the mean (no optimism).
EXPLORE_TARGET_REDUCTIONS: tuple[str, ...] = ("max", "mean")

# Where BOXD's (n, k) come from when not given: its defaults, or the paper's Table 2 per task.
PRESETS: tuple[str, ...] = ("default", "paper")

# The acting policy's annealing schedules; fixed:x holds the threshold at x in [0, 1].
SCHEDULES: tuple[str, ...] = ("step", "linear", "fixed:x")
