"""Networks: the multi-stage Transformer (MST), the sequential latent Transformer (SLT),
the SAC heads, and the baselines' encoders (LSTM, CNN, Decision Transformer)."""
