"""Baselines the guardrail is compared with (thesis Sec. 5.1.1, Table 5.1, Appendix C).

* :mod:`guardrl.baselines.dwa`: the Dynamic Window Approach, a geometric local planner
  around the nominal action (Sec. 2.1.2, Table C.1).
* :mod:`guardrl.baselines.recovery_rl`: Recovery RL, a learned risk critic with a takeover
  policy (Table C.2).

Nothing is imported here, so importing one baseline does not pull in the other's
dependencies (Recovery RL needs torch, DWA only numpy).
"""
