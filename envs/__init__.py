"""Environments: batched simulator, traffic policies, Gymnasium/PettingZoo adapters."""
