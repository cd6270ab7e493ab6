"""Decision makers: SAC on a given encoder (with the SLT), DrQ, PPO, the Decision Transformer,
and the rule-based drivers. They take built networks and data stores; names become agents
in `scenerep.registry`."""
