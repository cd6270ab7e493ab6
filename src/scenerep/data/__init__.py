"""What the learners store and sample: the replay buffer with future windows (SAC family),
PPO's rollout, and the Decision Transformer's episode dataset. Each saves and loads itself
without unpickling."""
