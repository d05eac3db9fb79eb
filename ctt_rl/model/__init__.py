"""The Categorical Traffic Transformer: network, sampler, decoder, losses (DESIGN §3)."""
